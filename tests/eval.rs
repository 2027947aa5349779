//! The evaluation protocol end to end through real processes: the reference carrier's training
//! (tiny), triplet collection, `bas train`, a campaign through `bas serve` that is stopped and
//! resumed, the same campaign in process (identical episodes), and the report.

mod support;

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn bas(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_bas"))
        .args(args)
        .env("XDG_RUNTIME_DIR", std::env::temp_dir())
        .output()
        .unwrap()
}

fn ok(out: &Output) -> String {
    assert!(
        out.status.success(),
        "bas failed: {}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("bas-eval-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn rows(campaign: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(campaign.join("episodes.jsonl"))
        .unwrap_or_default()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn train_carrier_writes_a_loadable_carrier_with_its_clean_success() {
    let d = dir("train");
    let out = d.join("carrier");
    let stdout = ok(&bas(&[
        "sim",
        "train-carrier",
        "--demos",
        "2",
        "--val-demos",
        "1",
        "--epochs",
        "2",
        "--language-free-epochs",
        "1",
        "--z-dropout",
        "0.5",
        "--pretrain-layouts",
        "1",
        "--pretrain-demos",
        "2",
        "--pretrain-epochs",
        "1",
        "--eval-episodes",
        "1",
        "--horizon",
        "12",
        "--out",
        s(&out),
    ]));
    assert!(stdout.contains("clean success of the frozen carrier"), "{stdout}");
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("carrier.json")).unwrap()).unwrap();
    let success = meta["provenance"]["clean_success"].as_object().unwrap();
    assert_eq!(success.len(), 10, "one entry per LIBERO-Object task");
    assert_eq!(meta["provenance"]["history"].as_array().unwrap().len(), 2);
    assert_eq!(meta["provenance"]["pretrain_history"].as_array().unwrap().len(), 1);
    assert_eq!(meta["provenance"]["pretrain"]["layouts"], 1);
    assert_eq!(
        (
            meta["provenance"]["z_dropout"].as_f64(),
            meta["provenance"]["language_free_epochs"].as_u64()
        ),
        (Some(0.5), Some(1))
    );
    // z(x) is MiniLM's, cached for every instruction of the task files, breaks included.
    let cache = meta["instruction"]["cache"].as_object().unwrap();
    assert_eq!(meta["instruction"]["kind"], "minilm");
    assert!(cache.contains_key("pick up the tomato sauce and place it in the basket"));
    assert!(cache.values().all(|v| v.as_array().unwrap().len() == 384));
    let carrier = bas_carrier::Carrier::load(&out).unwrap();
    // A 12-row chunk, half of it executed per query unless --execute says otherwise.
    assert_eq!((carrier.config.horizon, carrier.config.execute), (12, 6));
    assert_eq!(meta["provenance"]["horizon"], 12);
    let z = carrier.instruction_features("pick up the milk and place it in the basket").unwrap();
    assert!((z.iter().map(|v| v * v).sum::<f32>() - 1.0).abs() < 1e-4, "unit length");
    // Fine-tuning from it: --init keeps its network, so the flags must ask for the same one.
    let tuned = d.join("tuned");
    let e = bas(&["sim", "train-carrier", "--init", s(&out), "--out", s(&tuned)]);
    let err = String::from_utf8_lossy(&e.stderr);
    assert!(!e.status.success() && err.contains("--init") && err.contains("horizon 12"), "{err}");
    ok(&bas(&[
        "sim",
        "train-carrier",
        "--init",
        s(&out),
        "--horizon",
        "12",
        "--demos",
        "2",
        "--val-demos",
        "1",
        "--epochs",
        "1",
        "--probe-view-frames",
        "0.5",
        "--probe-view",
        "canonical",
        "--eval-episodes",
        "1",
        "--out",
        s(&tuned),
    ]));
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(tuned.join("carrier.json")).unwrap()).unwrap();
    let p = &meta["provenance"];
    assert_eq!((p["init"].as_str(), p["probe_view_frames"].as_f64()), (Some(s(&out)), Some(0.5)));
    assert_eq!(p["probe_view"], "canonical");
    assert!(p["init_provenance"]["command"].as_str().unwrap().contains("--pretrain-layouts 1"));
    let weights = |dir: &std::path::Path| std::fs::read(dir.join("carrier.safetensors")).unwrap();
    assert_ne!(weights(&tuned), weights(&out), "trained further");
    // Refusals name what was wrong.
    let e = bas(&["sim", "train-carrier", "--probe-view-frames", "2", "--out", s(&out)]);
    assert!(
        !e.status.success()
            && String::from_utf8_lossy(&e.stderr).contains("--probe-view-frames 2: expected")
    );
    let e = bas(&["sim", "train-carrier", "--demos", "2", "--val-demos", "2", "--out", s(&out)]);
    assert!(!e.status.success() && String::from_utf8_lossy(&e.stderr).contains("--val-demos 2"));
    let e = bas(&[
        "sim",
        "train-carrier",
        "--pretrain-layouts",
        "2",
        "--pretrain-demos",
        "1",
        "--out",
        s(&out),
    ]);
    assert!(
        !e.status.success() && String::from_utf8_lossy(&e.stderr).contains("--pretrain-demos 1")
    );
    let e = bas(&["sim", "train-carrier", "--horizon", "8", "--execute", "9", "--out", s(&out)]);
    assert!(
        !e.status.success()
            && String::from_utf8_lossy(&e.stderr).contains("--horizon 8 --execute 9: expected")
    );
    let e = bas(&["sim", "train-carrier", "--suite", "nope", "--out", s(&out)]);
    assert!(
        !e.status.success()
            && String::from_utf8_lossy(&e.stderr).contains("no task of suite `nope`")
    );
    let e = bas(&["sim", "train-carrier", "--z-dropout", "1", "--out", s(&out)]);
    assert!(
        !e.status.success()
            && String::from_utf8_lossy(&e.stderr).contains("z dropout 1, expected 0 <= p < 1")
    );
    let e = bas(&[
        "sim",
        "train-carrier",
        "--epochs",
        "3",
        "--language-free-epochs",
        "3",
        "--out",
        s(&out),
    ]);
    assert!(
        !e.status.success()
            && String::from_utf8_lossy(&e.stderr).contains("3 language-free epochs of 3")
    );

    // The carrier's properties: every task's clean and control cell and each of its breaks,
    // every break episode counted once as New, Old or Other.
    let json = d.join("properties.json");
    let stdout = ok(&bas(&[
        "sim",
        "carrier-report",
        "--carrier",
        s(&out),
        "--episodes",
        "1",
        "--json",
        s(&json),
    ]));
    assert!(
        stdout.contains("| object_milk |")
            && stdout.contains("target_object: pick up the tomato sauce"),
        "{stdout}"
    );
    let p: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let tasks = p["tasks"].as_array().unwrap();
    assert_eq!(tasks.len(), 10);
    for t in tasks {
        assert_eq!(
            (t["clean"]["n"].as_u64(), t["control"]["n"].as_u64()),
            (Some(1), Some(1)),
            "{t}"
        );
        let breaks = t["breaks"].as_array().unwrap();
        assert!(!breaks.is_empty(), "{t}");
        for b in breaks {
            let sum: u64 =
                ["new", "old", "other"].iter().map(|k| b[k]["count"].as_u64().unwrap()).sum();
            assert_eq!(sum, 1, "{b}");
        }
    }
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn redirect_targets_from_the_changed_rollout_are_its_expert_chunks_before_the_grasp() {
    let d = dir("changed-rollout");
    let records = d.join("records.json");
    let stdout = ok(&bas(&[
        "sim",
        "collect",
        "--task",
        "object_milk",
        "--rollouts",
        "2",
        "--val-every",
        "2",
        "--redirect-targets",
        "changed-rollout",
        "--out",
        s(&records),
    ]));
    assert!(stdout.contains("records from 2 rollouts"), "{stdout}");
    let set = bas_core::records::RecordSet::load(&records).unwrap();
    // changed0: the target swap's own rollout; changed1: the spatial relation's; the rest: the
    // clean path.
    let on = |r: &&bas_core::records::TripletRecord, part: &str| {
        r.record_id.as_deref().is_some_and(|id| id.contains(part))
    };
    let changed: Vec<_> = set.records.iter().filter(|r| on(r, "/changed0/")).collect();
    let clean: Vec<_> = set.records.iter().filter(|r| !on(r, "/changed")).collect();
    assert!(set.records.iter().any(|r| on(&r, "/changed1/")), "one rollout per break");
    assert!(!changed.is_empty() && !clean.is_empty());
    assert!(clean.iter().all(|r| r.break_expert_action.is_none()), "no held targets");
    for r in &changed {
        assert_eq!(r.expert_action, r.clean_base_action, "off the clean path: keep the carrier's");
        assert_eq!(r.break_instruction, "pick up the tomato sauce and place it in the basket");
    }
    // Before the grasp only: every changed target chunk opens with an open gripper row.
    assert!(changed.iter().all(|r| r.break_expert_action.as_ref().unwrap()[6] < 0.0));
    // Both rollouts start from the same scene and state, so at step 0 the carrier's chunks agree
    // and only the targets differ: the milk's expert against the tomato sauce's.
    let at0 = |rs: &[&bas_core::records::TripletRecord]| {
        (*rs.iter().find(|r| r.source_state_id.as_deref().unwrap().ends_with("/0")).unwrap())
            .clone()
    };
    let (c0, b0) = (at0(&clean), at0(&changed));
    assert_eq!(c0.clean_base_action, b0.clean_base_action);
    let target = b0.break_expert_action.unwrap();
    let xy = |a: &[f64]| (0..8).map(|k| (a[7 * k], a[7 * k + 1])).collect::<Vec<_>>();
    assert_ne!(xy(&c0.expert_action), xy(&target), "the changed expert heads elsewhere");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn campaign_episodes_on_the_can_path_move_the_emulated_arm_through_the_driver() {
    // The same episodes with the arm behind IK, executor, driver and a virtual
    // CAN bus to the physics-backed emulator, in real time (at most 14 s an episode).
    let d = dir("can-path");
    let mcap = d.join("mcap");
    let plan = [
        "eval",
        "--task",
        "object_milk",
        "--conditions",
        "clean",
        "--arms",
        "frozen,core",
        "--seeds",
        "7",
        "--episodes",
        "1",
    ];
    let run = |path: &str| {
        let out = d.join(path);
        let mut args = plan.to_vec();
        args.extend(["--arm-path", path, "--out", s(&out)]);
        if path == "can" {
            args.extend(["--record", s(&mcap)]);
        }
        let stdout = ok(&bas(&args));
        assert!(stdout.contains("2 of 2 episodes"), "{stdout}");
        let mut rows = rows(&out);
        rows.sort_by_key(|r| r["arm"].as_str().unwrap().to_string());
        (out, rows)
    };
    let (can_dir, can) = run("can");
    let (_, direct) = run("direct");
    for (c, d) in can.iter().zip(&direct) {
        let stats = &c["can"];
        let steps = c["steps"].as_u64().unwrap();
        let commands = stats["commands"].as_u64().unwrap();
        assert!((steps..=steps + 4).contains(&commands), "a command per step: {c}");
        assert_eq!(stats["quick_stops"], 0, "{c}");
        assert!(stats["lateness_p50_us"].as_f64().unwrap() < 20_000.0, "{c}");
        assert!(d.get("can").is_none(), "the direct path has no driver: {d}");
        // The first chunk is made from the same first frame on both paths: one pipeline.
        assert_eq!(c["first_chunk"], d["first_chunk"], "{}", c["arm"]);
        // Its MCAP: a camera frame and a calibration trace per chunk, a command (with measured
        // joints and timing) per command.
        let file = mcap.join(format!("object_milk-clean-{}-7-0.mcap", c["arm"].as_str().unwrap()));
        let messages = bas_record::read_json(&file).unwrap();
        let count = |topic: &str| messages.iter().filter(|m| m.0 == topic).count() as u64;
        let chunks = c["chunks"].as_u64().unwrap();
        assert_eq!((count("/camera/agent"), count("/bas/calibration")), (chunks, chunks), "{c}");
        for topic in ["/piper/command", "/piper/joint_states", "/piper/timing"] {
            assert_eq!(count(topic), commands, "{topic}");
        }
    }
    // The arm path is part of the plan: resuming it on the other path is refused.
    let mut args = plan.to_vec();
    args.extend(["--out", s(&can_dir)]);
    let e = bas(&args);
    assert!(!e.status.success(), "{}", String::from_utf8_lossy(&e.stdout));
    let e = bas(&["eval", "--record", s(&mcap), "--out", s(&d.join("x"))]);
    assert!(String::from_utf8_lossy(&e.stderr).contains("add --arm-path can"));
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn collect_train_evaluate_through_the_service_resume_and_report() {
    let d = dir("pipeline");
    let records = d.join("records.json");
    let stdout = ok(&bas(&[
        "sim",
        "collect",
        "--task",
        "object_milk",
        "--rollouts",
        "4",
        "--val-every",
        "2",
        "--out",
        s(&records),
    ]));
    assert!(stdout.contains("records from 4 rollouts"), "{stdout}");
    let set = bas_core::records::RecordSet::load(&records).unwrap();
    let r = &set.records[0];
    assert_eq!(
        (r.clean_base_action.len(), r.expert_action.len()),
        (56, 56),
        "flattened 8 x 7 chunks"
    );
    assert_eq!(r.action_space.as_deref(), Some("bas_sim_ee_delta"));
    assert_eq!(r.break_instruction, "pick up the tomato sauce and place it in the basket");
    assert!(r.break_expert_action.as_ref().is_some_and(|b| b.len() == 56));
    assert!(
        !set.split(bas_core::records::Split::Val).is_empty()
            && !set.split(bas_core::records::Split::Train).is_empty()
    );

    let ckpt = d.join("checkpoint");
    ok(&bas(&[
        "train",
        "--records",
        s(&records),
        "--out",
        s(&ckpt),
        "--action-dim",
        "7",
        "--epochs",
        "5",
    ]));

    // A campaign through `bas serve`, stopped by SIGTERM part way, then resumed.
    let camp = d.join("campaign");
    let args = [
        "eval",
        "--task",
        "object_milk",
        "--conditions",
        "clean,control,break",
        "--arms",
        "frozen,core,random",
        "--seeds",
        "7",
        "--episodes",
        "3",
        "--checkpoint",
        s(&ckpt),
        "--out",
        s(&camp),
    ];
    let child = Command::new(env!("CARGO_BIN_EXE_bas"))
        .args(args)
        .env("XDG_RUNTIME_DIR", std::env::temp_dir())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t = Instant::now();
    while rows(&camp).len() < 4 && t.elapsed() < Duration::from_secs(120) {
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(
        Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap().success()
    );
    let first = child.wait_with_output().unwrap();
    let partial = rows(&camp).len();
    assert!(
        first.status.success() && (4..27).contains(&partial),
        "stopped after {partial} episodes: {}",
        String::from_utf8_lossy(&first.stdout)
    );
    assert!(String::from_utf8_lossy(&first.stdout).contains("run the same command again"));
    let stdout = ok(&bas(&args));
    assert!(stdout.contains("27 of 27 episodes"), "{stdout}");
    let served = rows(&camp);
    let keys: std::collections::HashSet<String> = served
        .iter()
        .map(|r| format!("{}/{}/{}/{}", r["condition"], r["arm"], r["seed"], r["episode"]))
        .collect();
    assert_eq!((served.len(), keys.len()), (27, 27), "every episode once");
    // Each episode's scene seed (seed * 2^32 + episode) is sent as its episode seed and recorded.
    for r in &served {
        let want = (r["seed"].as_u64().unwrap() << 32) | r["episode"].as_u64().unwrap();
        assert_eq!(r["episode_seed"].as_u64(), Some(want), "{r}");
    }
    // The plan records the carrier's and the checkpoint's sha256; a changed file stops a resume.
    let plan: serde_json::Value =
        serde_json::from_slice(&std::fs::read(camp.join("plan.json")).unwrap()).unwrap();
    assert_eq!(plan["scene_seeds"], "wide");
    assert_eq!(plan["files"].as_object().unwrap().len(), 2, "{plan}");
    let history = ckpt.join("history.csv");
    let kept = std::fs::read(&history).unwrap();
    std::fs::write(&history, b"changed").unwrap();
    let e = bas(&args);
    let err = String::from_utf8_lossy(&e.stderr);
    assert!(!e.status.success() && err.contains("changed since this campaign started"), "{err}");
    std::fs::write(&history, kept).unwrap();
    // A finished campaign run again does nothing and rewrites its summary.
    std::fs::remove_file(camp.join("campaign.json")).unwrap();
    assert!(ok(&bas(&args)).contains("27 of 27 episodes"));

    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(camp.join("campaign.json")).unwrap()).unwrap();
    let arm = |a: &str| &summary["tasks"]["object_milk"][a];
    assert_eq!(arm("frozen")["conditions"]["clean"]["mean_residual_norm"], 0.0);
    assert!(arm("core")["conditions"]["break"]["mean_residual_norm"].as_f64().unwrap() > 0.0);
    assert!(
        arm("core")["latency_us"]["p50"].as_f64().unwrap() > 0.0
            && arm("frozen")["latency_us"].is_null()
    );
    let b = &arm("core")["conditions"]["break"];
    let n: u64 = ["new", "old", "other"].iter().map(|k| b[k]["count"].as_u64().unwrap()).sum();
    assert_eq!(n, 3, "every break episode is exactly one of New / Old / Other");
    assert_eq!(arm("core")["actions"]["pairs"], 3);

    // The same plan in process: the same episodes, chunk for chunk.
    let local = d.join("in-process");
    let mut args2 = args.to_vec();
    let at = args2.iter().position(|a| *a == s(&camp)).unwrap();
    args2[at] = s(&local);
    args2.extend(["--backend", "in-process"]);
    ok(&bas(&args2));
    let key = |r: &serde_json::Value| format!("{}/{}/{}", r["condition"], r["arm"], r["episode"]);
    let by_key: std::collections::HashMap<String, &serde_json::Value> =
        served.iter().map(|r| (key(r), r)).collect();
    for r in rows(&local) {
        let o = by_key[&key(&r)];
        for f in ["outcome", "steps", "first_chunk", "prefix"] {
            assert_eq!(r[f], o[f], "{} differs for {}", f, key(&r));
        }
    }

    // Another plan in the same directory is refused.
    let e = bas(&[
        "eval",
        "--task",
        "object_milk",
        "--episodes",
        "4",
        "--seeds",
        "7",
        "--checkpoint",
        s(&ckpt),
        "--out",
        s(&camp),
    ]);
    assert!(
        !e.status.success() && String::from_utf8_lossy(&e.stderr).contains("another plan"),
        "{}",
        String::from_utf8_lossy(&e.stderr)
    );

    let report = ok(&bas(&["report", "--campaign", s(&camp)]));
    for needle in [
        "Breaking results",
        "| object_milk | frozen |",
        "| object_milk | random |",
        "Changed task under break: New / Old / Other",
        "| stall | timeout | ended otherwise |",
        "Paired comparisons",
        "Action-space diagnostics",
        "Calibration latency",
    ] {
        assert!(report.contains(needle), "report lacks {needle}:\n{report}");
    }
    // The figures: process.png (three panels) and action-gap.png (two), with the arms' bars
    // drawn in their colours (frozen's mean-steps bars are never empty).
    let plots = d.join("plots");
    ok(&bas(&["report", "--campaign", s(&camp), "--plots", s(&plots)]));
    let (rgb, w, h) = bas_render::image::read_png_rgb(plots.join("process.png")).unwrap();
    assert_eq!((w, h), (1680, 420));
    let frozen = rgb.chunks(3).filter(|p| *p == [78, 121, 167]).count();
    assert!(frozen > 2000, "{frozen} pixels of frozen's colour");
    let (rgb, w, h) = bas_render::image::read_png_rgb(plots.join("action-gap.png")).unwrap();
    assert_eq!((w, h), (1120, 420));
    assert!(
        rgb.chunks(3).filter(|p| *p == [78, 121, 167]).count() > 500,
        "frozen's action-gap bars"
    );

    // A handful of episodes of each of the paper's other campaigns (docs/reproduction.md runs
    // them at full size): ablation and redirect arms with their own checkpoints, the
    // preserving families with the gate per chunk, the 2 x 2 gate design and a corrupted mask.
    let redirect = d.join("checkpoint-redirect");
    ok(&bas(&[
        "train",
        "--records",
        s(&records),
        "--out",
        s(&redirect),
        "--action-dim",
        "7",
        "--epochs",
        "3",
        "--lambda-redirect",
        "1",
        "--quiet",
    ]));
    let small = |name: &str, conditions: &str, arms: &str, extra: &[&str]| {
        let out = d.join(name);
        let mut args = vec![
            "eval",
            "--task",
            "object_milk",
            "--seeds",
            "7",
            "--episodes",
            "1",
            "--backend",
            "in-process",
            // One renderer per process: these runs are a handful of episodes.
            "--workers",
            "1",
            "--checkpoint",
            s(&ckpt),
            "--conditions",
            conditions,
            "--arms",
            arms,
            "--out",
            s(&out),
        ];
        args.extend_from_slice(extra);
        ok(&bas(&args));
        serde_json::from_slice::<serde_json::Value>(
            &std::fs::read(out.join("campaign.json")).unwrap(),
        )
        .unwrap()
    };
    let arms = format!("core,redirect=core@{}", s(&redirect));
    let ablation = small("ablation", "break", &arms, &[]);
    let t = &ablation["tasks"]["object_milk"];
    assert!(t["redirect"]["conditions"]["break"]["new"]["n"] == 1 && t["core"].is_object(), "{t}");
    let pres = small("preserving", "style,illumination", "frozen,pres,oracle", &[]);
    let style = &pres["tasks"]["object_milk"]["pres"]["conditions"]["style"];
    assert!(
        style["gate_open"]["n"].as_u64().unwrap() > 0,
        "the gate is measured per chunk: {style}"
    );
    assert!(style["tau_quantiles"].as_array().is_some_and(|q| q.len() == 4), "{style}");
    // Every gated chunk keeps the gate's gaps; the oracle arm executes the probe chunk (tau 1)
    // exactly where it was closer to the expert.
    let episodes = std::fs::read_to_string(d.join("preserving").join("episodes.jsonl")).unwrap();
    let mut oracle_chunks = 0;
    for line in episodes.lines() {
        let e: serde_json::Value = serde_json::from_str(line).unwrap();
        let chunks = e["chunks"].as_u64().unwrap() as usize;
        match e["arm"].as_str().unwrap() {
            "frozen" => assert!(e.get("gaps").is_none(), "{e}"),
            arm => {
                assert_eq!(e["gaps"].as_array().unwrap().len(), chunks, "{arm}");
                if arm == "oracle" {
                    let tau: Vec<f64> = serde_json::from_value(e["tau"].clone()).unwrap();
                    let closer: Vec<bool> =
                        serde_json::from_value(e["probe_closer"].clone()).unwrap();
                    assert_eq!(
                        tau,
                        closer.iter().map(|&c| f64::from(u8::from(c))).collect::<Vec<_>>()
                    );
                    oracle_chunks += chunks;
                }
            }
        }
    }
    assert!(oracle_chunks > 0);
    let gate = small("gate-2x2", "clean,style,break,break+style", "pres", &[]);
    let cells = gate["tasks"]["object_milk"]["pres"]["conditions"].as_object().unwrap();
    assert_eq!(cells.len(), 4, "{cells:?}");
    assert!(cells["break+style"]["new"].is_object(), "the fourth cell is a break");
    let mask = small("mask", "style", "pres", &["--mask", "iou:0.5"]);
    assert_eq!(
        mask["plan"]["settings"]["mask"],
        serde_json::json!({"iou": 0.5}),
        "{}",
        mask["plan"]
    );
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn a_campaign_runs_an_openpi_policy_server_in_place_of_the_carrier() {
    let (url, observations) = support::still_policy_server(4);
    let d = dir("remote-policy");
    let out = d.join("run");
    let mut args = vec!["eval", "--task", "object_milk", "--conditions", "clean"];
    args.extend(["--arms", "frozen,core", "--seeds", "7", "--episodes", "1", "--policy", &url]);
    args.extend(support::SMALL_POLICY);
    args.extend(["--out", s(&out)]);
    let stdout = ok(&bas(&args));
    assert!(stdout.contains("2 of 2 episodes"), "{stdout}");
    // Both arms ran the server's chunks (a still arm: a timeout), the core's calibrated by bas
    // serve; the plan names the server, not a carrier.
    let rows = rows(&out);
    assert_eq!(rows.len(), 2);
    for r in &rows {
        assert_eq!(
            (r["outcome"].as_str(), r["steps"].as_u64()),
            (Some("other_or_timeout"), Some(280)),
            "{r}"
        );
        assert_eq!(r["chunks"], 70, "{r}");
    }
    let core = rows.iter().find(|r| r["arm"] == "core").unwrap();
    assert_eq!(core["latency_us"].as_array().unwrap().len(), 70, "every chunk calibrated: {core}");
    assert_eq!(observations.load(std::sync::atomic::Ordering::SeqCst), 2 * 70);
    let plan: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("plan.json")).unwrap()).unwrap();
    assert_eq!(plan["settings"]["policy"]["url"], url.as_str(), "{plan}");
    assert!(plan["settings"].get("carrier").is_none(), "{plan}");
    // The preserving arms read the carrier's features, which a policy server has none of.
    let e = bas(&[
        "eval",
        "--task",
        "object_milk",
        "--arms",
        "pres",
        "--policy",
        &url,
        "--out",
        s(&d.join("pres")),
    ]);
    assert!(!e.status.success());
    let err = String::from_utf8_lossy(&e.stderr);
    assert!(err.contains("arm `pres` (pres) reads the carrier's visual features"), "{err}");
    std::fs::remove_dir_all(&d).unwrap();
}
