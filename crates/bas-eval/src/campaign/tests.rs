//! Plans, keys, the store (resume, refusals), summaries and their statistics.

use super::*;
use crate::rollout::EpisodeResult;
use bas_sim::episode::Outcome;
use std::collections::{BTreeMap, HashSet};
use std::io::Write;
use std::path::{Path, PathBuf};

#[test]
fn wilson_matches_known_values() {
    // 90/100: (0.8256, 0.9448); 0/20: (0, 0.1611); n = 0 says nothing.
    let (lo, hi) = wilson(90, 100);
    assert!((lo - 0.8256).abs() < 1e-3 && (hi - 0.9448).abs() < 1e-3, "{lo} {hi}");
    let (lo, hi) = wilson(0, 20);
    assert!(lo == 0.0 && (hi - 0.1611).abs() < 1e-3, "{hi}");
    assert_eq!(wilson(0, 0), (0.0, 1.0));
}

fn plan() -> Plan {
    let arm = |n: &str, m| Arm { name: n.into(), mode: m, checkpoint: None, oracle_gate: false };
    Plan {
        tasks: vec!["t".into()],
        conditions: vec!["clean".into(), "control".into(), "break".into()],
        arms: vec![arm("frozen", bas_gate::Mode::Frozen), arm("core", bas_gate::Mode::Core)],
        seeds: vec![7, 11],
        episodes: 2,
        settings: serde_json::json!({"mask": "ground_truth"}),
        scene_seeds: SceneSeeds::Wide,
        files: BTreeMap::from([("carrier".to_string(), "aa".to_string())]),
    }
}

#[test]
fn the_gate_is_open_above_the_stated_tau_and_the_cell_reports_its_distribution() {
    let key = Key {
        task: "t".into(),
        condition: "style".into(),
        arm: "pres".into(),
        seed: 7,
        episode: 0,
    };
    let mut r = row(key, Outcome::Success, 0.0);
    r.result.tau = vec![0.0, 0.05, 0.1, 0.5, 0.9];
    r.result.probe_closer = vec![false, true, true, true, false];
    let s = condition_summary(&[&r], false);
    // 0.05 and 0.1 are not above OPEN_TAU (0.1): two of five chunks are open.
    assert_eq!((s.gate_open.count, s.gate_open.n), (2, 5));
    let f = |v: f32| f64::from(v);
    assert_eq!(s.tau_quantiles, Some([0.0, f(0.1), f(0.9), f(0.9)]));
    // Open while not closer: the 0.9 chunk; closer while shut: the 0.05 and 0.1 chunks.
    assert_eq!(s.false_activation.map(|r| (r.count, r.n)), Some((1, 5)));
    assert_eq!(s.false_negative.map(|r| (r.count, r.n)), Some((2, 3)));
    // No gaps recorded (records older than the field): no evidence.
    assert_eq!(s.evidence, None);
    // The visual gap is larger on every closer chunk: AUC 1; the semantic gap is the same
    // everywhere: 0.5; the action gap is smaller on the closer chunks: 0.
    r.result.gaps =
        vec![[0.1, 0.2, 0.9], [0.5, 0.2, 0.1], [0.6, 0.2, 0.2], [0.7, 0.2, 0.3], [0.2, 0.2, 0.8]];
    let e = condition_summary(&[&r], false).evidence.unwrap();
    assert_eq!((e.closer_chunks, e.other_chunks), (3, 2));
    assert_eq!(e.auc, [1.0, 0.5, 0.0]);
    assert_eq!(e.closer_p50.map(|v| v as f32), [0.6, 0.2, 0.2]);
    // Half the pairs ordered: 0.5.
    assert_eq!(auc(&[1.0, 3.0], &[2.0, 2.0]), Some(0.5));
    assert_eq!(auc(&[1.0], &[]), None);
}

#[test]
fn wide_scene_seeds_never_collide_and_legacy_ones_do() {
    let key = |seed, episode| Key {
        task: "t".into(),
        condition: "clean".into(),
        arm: "a".into(),
        seed,
        episode,
    };
    let mut p = plan();
    assert_ne!(p.scene_seed(&key(7, 1000)), p.scene_seed(&key(8, 0)));
    assert_eq!(p.scene_seed(&key(7, 3)), (7 << 32) + 3);
    p.seeds = vec![1 << 32];
    assert!(p.validate().unwrap_err().to_string().contains("below 2^32"));
    p.scene_seeds = SceneSeeds::Legacy;
    assert_eq!(p.scene_seed(&key(7, 1000)), p.scene_seed(&key(8, 0)));
    // A plan written before the field reads as legacy, so it resumes on its own scenes.
    let mut old = serde_json::to_value(plan()).unwrap();
    old.as_object_mut().unwrap().remove("scene_seeds");
    let old: Plan = serde_json::from_value(old).unwrap();
    assert_eq!(old.scene_seeds, SceneSeeds::Legacy);
}

#[test]
fn a_directory_digest_follows_its_files_and_a_changed_file_refuses_the_resume() {
    let root = std::env::temp_dir().join(format!("bas-digest-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let files = root.join("carrier");
    std::fs::create_dir_all(&files).unwrap();
    std::fs::write(files.join("carrier.json"), "{}").unwrap();
    let d1 = digest_dir(&files).unwrap();
    assert_eq!(d1, digest_dir(&files).unwrap());
    std::fs::write(files.join("carrier.json"), "{ }").unwrap();
    assert_ne!(digest_dir(&files).unwrap(), d1);
    assert!(digest_dir(&root.join("missing")).unwrap_err().to_string().contains("missing"));

    let camp = root.join("campaign");
    Store::open(&camp, &plan()).unwrap();
    let mut changed = plan();
    changed.files.insert("carrier".into(), "bb".into());
    let e = Store::open(&camp, &changed).err().unwrap().to_string();
    assert!(e.contains("carrier changed since this campaign started (sha256 aa, now bb)"), "{e}");
    // A campaign started before digests (none stored) resumes, keeping its legacy seeding.
    let mut legacy = plan();
    legacy.files.clear();
    legacy.scene_seeds = SceneSeeds::Legacy;
    let camp2 = root.join("legacy");
    Store::open(&camp2, &legacy).unwrap();
    let s = Store::open(&camp2, &plan()).unwrap();
    assert_eq!(s.plan.scene_seeds, SceneSeeds::Legacy);
    std::fs::remove_dir_all(&root).unwrap();
}

fn row(key: Key, outcome: Outcome, first: f32) -> Row {
    let result = EpisodeResult {
        outcome,
        episode_seed: 0,
        steps: 10,
        timed_out: outcome == Outcome::OtherOrTimeout,
        chunks: 3,
        first_chunk: vec![first; 7],
        prefix: vec![first; 7],
        tau: vec![0.0],
        residual_norm: vec![0.1],
        latency_us: vec![5.0],
        probe_closer: Vec::new(),
        gaps: Vec::new(),
        tcp_track: Vec::new(),
        can: None,
    };
    Row { key, result }
}

/// A timed-out row whose TCP moves `speed` m per step (sampled every 8 steps) until it ends at
/// step 280.
fn timed_out_moving(key: Key, speed: f32) -> Row {
    let mut r = row(key, Outcome::OtherOrTimeout, 0.0);
    r.result.steps = 280;
    r.result.tcp_track =
        (0..=35).map(|k| (k * 8, [0.1 + speed * (k * 8) as f32, 0.0, 0.2])).collect();
    r
}

#[test]
fn a_stall_is_a_timeout_whose_arm_stayed_put_over_the_last_steps() {
    let key = || plan().keys()[0].clone();
    // Still: 1 mm per step is 4 cm in 40 steps (moving); 0.1 mm per step is 4 mm (still).
    assert_eq!(ended_still(&timed_out_moving(key(), 0.001).result), Some(false));
    assert_eq!(ended_still(&timed_out_moving(key(), 0.0001).result), Some(true));
    // Moving early, still for the last 40 steps: a stall.
    let mut r = timed_out_moving(key(), 0.0);
    for (s, p) in r.result.tcp_track.iter_mut() {
        if *s < 240 {
            p[0] = 0.5;
        }
    }
    assert_eq!(ended_still(&r.result), Some(true));
    // One excursion of 3 cm inside the window is not a stall.
    r.result.tcp_track[32].1[2] += 0.03;
    assert_eq!(ended_still(&r.result), Some(false));
    // A track that does not reach back over the window says nothing about it: not a stall.
    r.result.tcp_track = vec![(270, [0.0; 3]), (280, [0.0; 3])];
    assert_eq!(ended_still(&r.result), Some(false));
    // Rows recorded before the track was kept: unknown.
    r.result.tcp_track.clear();
    assert_eq!(ended_still(&r.result), None);
}

#[test]
fn mcnemar_exact_matches_the_binomial_tail() {
    // 0 vs 5 discordant: 2 / 2^5; 1 vs 9: 2 (1 + 10) / 2^10; symmetric; no discordance: 1.
    assert!((mcnemar_exact(0, 5) - 0.0625).abs() < 1e-12);
    assert!((mcnemar_exact(1, 9) - 22.0 / 1024.0).abs() < 1e-12);
    assert_eq!(mcnemar_exact(9, 1), mcnemar_exact(1, 9));
    assert_eq!(mcnemar_exact(4, 4), 1.0);
    assert_eq!(mcnemar_exact(0, 0), 1.0);
    // Large counts neither overflow nor vanish: 0 vs 1000 is 2^-999 (a normal f64), 500 vs 600
    // about 0.0028.
    let tiny = mcnemar_exact(0, 1000);
    assert!(tiny > 0.0 && (tiny.log2() + 999.0).abs() < 1e-6, "{tiny}");
    let mid = mcnemar_exact(500, 600);
    assert!((0.002..0.004).contains(&mid), "{mid}");
}

#[test]
fn breaks_split_other_into_stall_and_timeout_and_arms_are_compared_on_the_same_scenes() {
    let p = plan();
    // frozen does the old task on every break; core stalls on seed 7 and keeps moving on seed
    // 11; clean: core loses episode 0 of seed 7 that frozen wins.
    let rows: Vec<Row> = p
        .keys()
        .into_iter()
        .map(|k| match (k.condition.as_str(), k.arm.as_str()) {
            ("break", "frozen") => row(k, Outcome::Old, 0.0),
            ("break", _) if k.seed == 7 => timed_out_moving(k, 0.0),
            ("break", _) => timed_out_moving(k, 0.01),
            ("clean", "core") if k.seed == 7 && k.episode == 0 => timed_out_moving(k, 0.01),
            _ => row(k, Outcome::Success, 0.0),
        })
        .collect();
    let s = summarize(&p, &rows, serde_json::Value::Null);
    let core = &s.tasks["t"]["core"].conditions;
    assert_eq!(core["break"].timeout.count, 4);
    assert_eq!(core["break"].stall.as_ref().map(|r| r.count), Some(2));
    assert_eq!(core["clean"].stall.as_ref().map(|r| (r.count, r.n)), Some((0, 4)));
    let test = |c: &str, o: &str| {
        s.paired
            .iter()
            .find(|t| t.condition == c && t.outcome == o)
            .unwrap_or_else(|| panic!("{c} {o}"))
    };
    let old = test("break", "old");
    assert_eq!((old.a.as_str(), old.b.as_str()), ("frozen", "core"));
    assert_eq!((old.pairs, old.both, old.a_only, old.b_only), (4, 0, 4, 0));
    assert!((old.p - 0.125).abs() < 1e-12);
    let clean = test("clean", "success");
    assert_eq!((clean.both, clean.a_only, clean.b_only), (3, 1, 0));
    assert_eq!(clean.p, 1.0);
    assert_eq!((test("break", "stall").b_only, test("break", "new").pairs), (2, 4));
    let md = crate::report::markdown(&s);
    let split = md
        .lines()
        .find(|l| {
            l.starts_with("| t | core |") && l.contains("(4/4)") && l.matches('|').count() == 9
        })
        .unwrap_or_else(|| panic!("{md}"));
    // New 0, Old 0, Other 4: stall 2, timeout 2, ended otherwise 0.
    assert!(
        split.ends_with(
            "| 50.0 [15.0, 85.0] (2/4) | 50.0 [15.0, 85.0] (2/4) | 0.0 [0.0, 49.0] (0/4) |"
        ),
        "{split}"
    );
    assert!(
        md.contains("| break | old | frozen | core | 4 | 0 | 4 | 0 | +100.0 | 0.1250 |"),
        "{md}"
    );
}

#[test]
fn a_committed_campaigns_gzipped_rows_give_the_same_summary() {
    use std::io::Write;
    let dir = std::env::temp_dir().join(format!("bas-campaign-gz-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let p = plan();
    let mut store = Store::open(&dir, &p).unwrap();
    for k in p.keys() {
        store.append(timed_out_moving(k, 0.0)).unwrap();
    }
    drop(store);
    let plain = load_summary(&dir).unwrap();
    let text = std::fs::read(dir.join("episodes.jsonl")).unwrap();
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
    gz.write_all(&text).unwrap();
    std::fs::write(dir.join("episodes.jsonl.gz"), gz.finish().unwrap()).unwrap();
    std::fs::remove_file(dir.join("episodes.jsonl")).unwrap();
    let packed = load_summary(&dir).unwrap();
    assert_eq!(packed, plain);
    assert_eq!(packed.episodes_done, p.keys().len());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_killed_campaign_resumes_without_losing_or_repeating_an_episode() {
    let dir = std::env::temp_dir().join(format!("bas-campaign-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let p = plan();
    let keys = p.keys();
    assert_eq!(keys.len(), 3 * 2 * 2 * 2);
    let mut s = Store::open(&dir, &p).unwrap();
    for k in &keys[..5] {
        s.append(row(k.clone(), Outcome::Success, 0.0)).unwrap();
    }
    drop(s);
    // A torn line, as if killed mid-write.
    let path = dir.join("episodes.jsonl");
    let mut f = std::fs::OpenOptions::new().append(true).open(&path).unwrap();
    f.write_all(b"{\"task\":\"t\",\"cond").unwrap();
    drop(f);
    let mut s = Store::open(&dir, &p).unwrap();
    assert_eq!(s.rows.len(), 5);
    let done = s.done();
    let todo: Vec<&Key> = keys.iter().filter(|k| !done.contains(k)).collect();
    assert_eq!(todo.len(), keys.len() - 5);
    for k in todo {
        s.append(row(k.clone(), Outcome::Success, 0.0)).unwrap();
    }
    drop(s);
    let s = Store::open(&dir, &p).unwrap();
    let unique: HashSet<Key> = s.rows.iter().map(|r| r.key.clone()).collect();
    assert_eq!((s.rows.len(), unique.len()), (keys.len(), keys.len()));
    // Another plan in the same directory is refused, naming what differs.
    let mut other = plan();
    other.episodes = 3;
    let e = Store::open(&dir, &other).err().unwrap().to_string();
    assert!(e.contains("episodes"), "{e}");
    let mut other = plan();
    other.settings = serde_json::json!({"mask": "none"});
    let e = Store::open(&dir, &other).err().unwrap().to_string();
    assert!(e.contains("settings"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn summary_counts_break_outcomes_and_pairs_conditions_by_seed() {
    let p = plan();
    let rows: Vec<Row> = p
        .keys()
        .into_iter()
        .map(|k| {
            let (o, first) = match (k.condition.as_str(), k.arm.as_str()) {
                ("break", "frozen") => (Outcome::Old, 0.0),
                ("break", _) => {
                    (if k.episode == 0 { Outcome::New } else { Outcome::OtherOrTimeout }, 1.0)
                }
                ("control", _) => (Outcome::Success, 0.1),
                _ => (
                    if k.seed == 7 && k.episode == 0 {
                        Outcome::OtherOrTimeout
                    } else {
                        Outcome::Success
                    },
                    0.0,
                ),
            };
            row(k, o, first)
        })
        .collect();
    let s = summarize(&p, &rows, serde_json::Value::Null);
    let frozen = &s.tasks["t"]["frozen"];
    assert_eq!(frozen.conditions["break"].clean_success.count, 4);
    assert_eq!(frozen.conditions["clean"].clean_success.count, 3);
    assert_eq!(frozen.control_break_gap, Some(0.0));
    let core = &s.tasks["t"]["core"];
    let b = &core.conditions["break"];
    assert_eq!(
        (
            b.new.as_ref().unwrap().count,
            b.old.as_ref().unwrap().count,
            b.other.as_ref().unwrap().count
        ),
        (2, 0, 2)
    );
    assert_eq!(core.control_break_gap, Some(100.0));
    let a = core.actions.as_ref().unwrap();
    assert_eq!(a.pairs, 4);
    assert_eq!(a.break_farther.count, 4);
    assert!((a.first_chunk_break - 7f64.sqrt()).abs() < 1e-6);
    assert!(frozen.actions.as_ref().unwrap().break_farther.count == 0);
    assert_eq!(core.latency_us.as_ref().unwrap().p50, 5.0);
}

#[test]
fn a_break_under_a_visual_shift_gets_the_changed_task_decomposition_and_no_pairing() {
    let mut p = plan();
    p.conditions.push("break+style".into());
    let rows: Vec<Row> = p
        .keys()
        .into_iter()
        .map(|k| {
            let o = if k.condition == "break+style" && k.episode == 0 {
                Outcome::Old
            } else {
                Outcome::OtherOrTimeout
            };
            row(k, o, 1.0)
        })
        .collect();
    let s = summarize(&p, &rows, serde_json::Value::Null);
    let b = &s.tasks["t"]["frozen"].conditions["break+style"];
    assert_eq!(
        (
            b.new.as_ref().unwrap().count,
            b.old.as_ref().unwrap().count,
            b.other.as_ref().unwrap().count
        ),
        (0, 2, 2)
    );
    assert_eq!(b.clean_success.count, 2, "Break(clean) counts the old task done");
    // The action pairs stay break vs control at the same seed: 4, not 8.
    assert_eq!(s.tasks["t"]["core"].actions.as_ref().unwrap().pairs, 4);
}

#[test]
fn each_break_family_gets_its_own_report_rows_and_gap() {
    let mut p = plan();
    p.conditions = [
        "clean",
        "control",
        "break:target_object",
        "break:spatial_relation",
        "break:target_object+style",
    ]
    .map(String::from)
    .to_vec();
    let rows: Vec<Row> = p
        .keys()
        .into_iter()
        .map(|k| {
            let o = match k.condition.as_str() {
                "break:target_object" | "break:target_object+style" => Outcome::Old,
                "break:spatial_relation" if k.episode == 0 => Outcome::New,
                "break:spatial_relation" => Outcome::OtherOrTimeout,
                _ => Outcome::Success,
            };
            row(k, o, 0.0)
        })
        .collect();
    let s = summarize(&p, &rows, serde_json::Value::Null);
    // The summary's one gap is the first plain break by name: control 100% - Break(clean) 0%.
    assert_eq!(s.tasks["t"]["frozen"].control_break_gap, Some(100.0));
    let md = crate::report::markdown(&s);
    let line = |prefix: &str, n: usize| {
        md.lines()
            .filter(|l| l.starts_with(prefix))
            .nth(n)
            .unwrap_or_else(|| panic!("{prefix}\n{md}"))
    };
    let head = "| t | frozen | break:target_object |";
    // Breaking table: Break(clean) 4/4 (the old task done on every swap), control - break 0.
    assert!(line(head, 0).ends_with("(4/4) | 0.0 |"), "{md}");
    assert!(
        line("| t | frozen | break:spatial_relation |", 0).ends_with("(0/4) | 100.0 |"),
        "{md}"
    );
    // Changed-task table: the swap is Old 4/4, the relation New 2/4 and Other 2/4.
    let swap = line(head, 1);
    assert!(swap.contains("(0/4) | 100.0") && swap.contains("(4/4) | 0.0"), "{swap}");
    let rel = line("| t | frozen | break:spatial_relation |", 1);
    assert_eq!(rel.matches("(2/4)").count(), 2, "{rel}");
    assert!(md.contains("| task | arm | break | clean |"), "{md}");
    // A break under a visual shift has no breaking row (no control to pair with), but its own
    // changed-task row, and no action pair.
    let cut = |from: &str, to: &str| &md[md.find(from).unwrap()..md.find(to).unwrap()];
    assert!(!cut("### Breaking", "### Changed").contains("+style"), "{md}");
    let shifted = cut("### Changed", "### Process")
        .lines()
        .find(|l| l.starts_with("| t | frozen | break:target_object+style |"))
        .unwrap_or_else(|| panic!("{md}"));
    assert!(shifted.contains("(4/4) | 0.0"), "{shifted}");
    assert_eq!(s.tasks["t"]["frozen"].actions.as_ref().unwrap().pairs, 4);
}

#[test]
fn an_oracle_arm_is_pres_with_the_expert_as_its_gate() {
    let ckpt = Path::new("ckpt");
    let o = Arm::parse("oracle", ckpt).unwrap();
    assert_eq!((o.name.as_str(), o.mode, o.oracle_gate), ("oracle", bas_gate::Mode::Pres, true));
    assert_eq!(o.checkpoint.as_deref(), Some(ckpt));
    let named = Arm::parse("upper=oracle@other", ckpt).unwrap();
    assert_eq!((named.name.as_str(), named.oracle_gate), ("upper", true));
    assert_eq!(named.checkpoint.as_deref(), Some(Path::new("other")));
    assert!(!Arm::parse("pres", ckpt).unwrap().oracle_gate);
    let e = Arm::parse("oracles", ckpt).unwrap_err().to_string();
    assert!(e.contains("oracles"), "{e}");
    // A plan written before the field reads as no oracle.
    let old: Arm = serde_json::from_str(r#"{"name":"pres","mode":"pres"}"#).unwrap();
    assert!(!old.oracle_gate);
}

/// A fresh campaign directory holding `n` rows of `plan()` (its first keys), and the bytes of its
/// `episodes.jsonl`.
fn store_with_rows(name: &str, n: usize) -> (PathBuf, Vec<u8>) {
    let dir = std::env::temp_dir().join(format!("bas-store-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let p = plan();
    let mut s = Store::open(&dir, &p).unwrap();
    for k in &p.keys()[..n] {
        s.append(row(k.clone(), Outcome::Success, 0.0)).unwrap();
    }
    drop(s);
    let bytes = std::fs::read(dir.join("episodes.jsonl")).unwrap();
    (dir, bytes)
}

/// The lines of `bytes`, each with its newline.
fn lines_of(bytes: &[u8]) -> Vec<Vec<u8>> {
    bytes.split_inclusive(|&b| b == b'\n').map(<[u8]>::to_vec).collect()
}

/// The files `episodes.jsonl.torn-*` in `dir`, sorted.
fn torn_copies(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.file_name().unwrap().to_string_lossy().starts_with("episodes.jsonl.torn-"))
        .collect();
    v.sort();
    v
}

#[test]
fn a_bad_line_in_the_middle_is_refused_by_its_number_and_nothing_is_deleted() {
    let (dir, bytes) = store_with_rows("middle", 6);
    let mut lines = lines_of(&bytes);
    lines[2] = b"{\"task\":\"t\",\"condi\n".to_vec();
    let corrupt = lines.concat();
    let path = dir.join("episodes.jsonl");
    std::fs::write(&path, &corrupt).unwrap();
    let e = Store::open(&dir, &plan()).err().expect("a bad middle line is refused").to_string();
    assert!(e.contains(&format!("{} line 3:", path.display())), "{e}");
    assert!(e.contains("nothing was deleted"), "{e}");
    assert_eq!(std::fs::read(&path).unwrap(), corrupt, "the file is unchanged byte for byte");
    assert!(torn_copies(&dir).is_empty());
    // bas report refuses it the same way.
    let e = load_summary(&dir).expect_err("the report refuses it too").to_string();
    assert!(e.contains("line 3:"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_torn_last_line_is_cut_its_bytes_kept_beside_the_file_and_the_rows_before_kept() {
    let (dir, bytes) = store_with_rows("torn", 5);
    let path = dir.join("episodes.jsonl");
    for tail in [&b"{\"task\":\"t\",\"cond"[..], &b"garbage that ends its line\n"[..]] {
        std::fs::write(&path, [&bytes[..], tail].concat()).unwrap();
        // The report counts the rows before and leaves the file as it is.
        assert_eq!(load_summary(&dir).unwrap().episodes_done, 5);
        assert_eq!(std::fs::read(&path).unwrap(), [&bytes[..], tail].concat());
        let s = Store::open(&dir, &plan()).unwrap();
        assert_eq!(s.rows.len(), 5);
        drop(s);
        assert_eq!(std::fs::read(&path).unwrap(), bytes, "only the torn line was cut");
        let copies = torn_copies(&dir);
        assert_eq!(copies.len(), 1, "{copies:?}");
        assert_eq!(std::fs::read(&copies[0]).unwrap(), tail, "the cut bytes are kept");
        std::fs::remove_file(&copies[0]).unwrap();
    }
    // A whole row whose newline was never written is a row: kept, its line ended.
    let lines = lines_of(&bytes);
    let unended = [&lines[..4].concat()[..], lines[4].strip_suffix(b"\n").unwrap()].concat();
    std::fs::write(&path, &unended).unwrap();
    let s = Store::open(&dir, &plan()).unwrap();
    assert_eq!(s.rows.len(), 5);
    drop(s);
    assert_eq!(std::fs::read(&path).unwrap(), bytes);
    assert!(torn_copies(&dir).is_empty());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_second_row_for_an_episode_is_refused_with_its_line_on_open_and_in_the_report() {
    let (dir, bytes) = store_with_rows("dup", 4);
    let mut lines = lines_of(&bytes);
    lines.insert(3, lines[1].clone()); // line 4 repeats line 2's key
    let dup = lines.concat();
    let path = dir.join("episodes.jsonl");
    std::fs::write(&path, &dup).unwrap();
    let e = Store::open(&dir, &plan()).err().expect("a duplicate is refused").to_string();
    assert!(e.contains("line 4: a second row for episode (task t"), "{e}");
    assert!(e.contains("the first is on line 2"), "{e}");
    assert_eq!(std::fs::read(&path).unwrap(), dup);
    // bas report refuses it too rather than count 5 of 4 episodes, also from the .gz.
    let e = load_summary(&dir).expect_err("the report refuses a duplicate").to_string();
    assert!(e.contains("line 4: a second row"), "{e}");
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    gz.write_all(&dup).unwrap();
    std::fs::write(dir.join("episodes.jsonl.gz"), gz.finish().unwrap()).unwrap();
    std::fs::remove_file(&path).unwrap();
    let e = load_summary(&dir).expect_err("the report refuses a duplicate").to_string();
    assert!(e.contains("episodes.jsonl.gz line 4: a second row"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_row_outside_the_plan_is_refused_with_its_line_on_open_and_in_the_report() {
    let (dir, bytes) = store_with_rows("outside", 3);
    let path = dir.join("episodes.jsonl");
    for (what, key) in [
        ("seed 99", Key { seed: 99, ..plan().keys()[0].clone() }),
        ("episode 2", Key { episode: 2, ..plan().keys()[0].clone() }),
        ("arm pres", Key { arm: "pres".into(), ..plan().keys()[0].clone() }),
        ("task u", Key { task: "u".into(), ..plan().keys()[0].clone() }),
        ("condition shift", Key { condition: "shift".into(), ..plan().keys()[0].clone() }),
    ] {
        let mut line = serde_json::to_vec(&row(key, Outcome::Success, 0.0)).unwrap();
        line.push(b'\n');
        let more = serde_json::to_vec(&row(plan().keys()[5].clone(), Outcome::Success, 0.0));
        let bad = [&bytes[..], &line, &more.unwrap(), b"\n"].concat();
        std::fs::write(&path, &bad).unwrap();
        let e = Store::open(&dir, &plan()).err().expect("an out-of-plan row is refused");
        let e = e.to_string();
        assert!(
            e.contains("line 4:") && e.contains("not an episode of this campaign's plan"),
            "{e}"
        );
        assert!(e.contains(what), "{what}: {e}");
        assert_eq!(std::fs::read(&path).unwrap(), bad, "{what}");
        let e = load_summary(&dir).expect_err("the report refuses it").to_string();
        assert!(e.contains("line 4:"), "{e}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

mod corruption {
    use super::*;
    use proptest::prelude::*;

    /// One way a rows file gets damaged.
    #[derive(Clone, Debug)]
    enum Damage {
        /// Overwrite the byte at this fraction of the file.
        Byte(f64, u8),
        /// Cut the file at this fraction (a kill mid-write, or a lost tail).
        Truncate(f64),
        /// Insert bytes at this fraction.
        Insert(f64, Vec<u8>),
        /// Append bytes (a torn or foreign tail).
        Append(Vec<u8>),
        /// Repeat line i (mod the number of lines) after line j.
        Repeat(usize, usize),
    }

    fn damage() -> impl Strategy<Value = Damage> {
        let frac = 0.0..1.0f64;
        let bytes = prop::collection::vec(
            prop_oneof![Just(b'\n'), Just(b'{'), Just(b'}'), Just(b'"'), any::<u8>()],
            0..12,
        );
        prop_oneof![
            (frac.clone(), any::<u8>()).prop_map(|(f, b)| Damage::Byte(f, b)),
            frac.clone().prop_map(Damage::Truncate),
            (frac, bytes.clone()).prop_map(|(f, b)| Damage::Insert(f, b)),
            bytes.prop_map(Damage::Append),
            (any::<usize>(), any::<usize>()).prop_map(|(i, j)| Damage::Repeat(i, j)),
        ]
    }

    fn apply(bytes: &mut Vec<u8>, d: &Damage) {
        let at = |f: f64, len: usize| ((f * len as f64) as usize).min(len);
        match d {
            Damage::Byte(f, b) if !bytes.is_empty() => {
                let i = at(*f, bytes.len() - 1);
                bytes[i] = *b;
            }
            Damage::Byte(..) => {}
            Damage::Truncate(f) => bytes.truncate(at(*f, bytes.len())),
            Damage::Insert(f, b) => {
                let i = at(*f, bytes.len());
                bytes.splice(i..i, b.iter().copied());
            }
            Damage::Append(b) => bytes.extend_from_slice(b),
            Damage::Repeat(i, j) => {
                let mut lines = lines_of(bytes);
                if !lines.is_empty() {
                    let l = lines[i % lines.len()].clone();
                    let j = j % lines.len();
                    lines.insert(j + 1, l);
                    *bytes = lines.concat();
                }
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]
        /// Random damage never loses a valid row: either the store opens with every complete
        /// valid row (newline ended, a row of the plan) kept, the file cut at most by its torn last
        /// line whose bytes are kept in a copy; or it refuses naming a line and the file is
        /// untouched.
        #[test]
        fn random_corruption_never_loses_a_valid_row(
            damages in prop::collection::vec(damage(), 1..4), n in 0usize..8,
        ) {
            let (dir, clean) = store_with_rows("prop", n);
            let mut bytes = clean;
            for d in &damages {
                apply(&mut bytes, d);
            }
            let path = dir.join("episodes.jsonl");
            std::fs::write(&path, &bytes).unwrap();
            let p = plan();
            let complete: Vec<serde_json::Value> = lines_of(&bytes)
                .iter()
                .filter_map(|l| l.strip_suffix(b"\n"))
                .filter_map(|l| serde_json::from_slice::<Row>(l).ok())
                .filter(|r| p.has(&r.key))
                .map(|r| serde_json::to_value(&r).unwrap())
                .collect();
            match Store::open(&dir, &p) {
                Ok(s) => {
                    let kept: Vec<serde_json::Value> =
                        s.rows.iter().map(|r| serde_json::to_value(r).unwrap()).collect();
                    drop(s);
                    for r in &complete {
                        prop_assert!(kept.contains(r), "a complete row was lost: {r}");
                    }
                    let after = std::fs::read(&path).unwrap();
                    let copies = torn_copies(&dir);
                    prop_assert!(copies.len() <= 1);
                    let cut: Vec<u8> = copies.first().map(|c| std::fs::read(c).unwrap()).unwrap_or_default();
                    // Nothing is gone: what stays and what was copied make up the damaged file
                    // (a whole last row may have had its newline added).
                    let whole = [&after[..], &cut[..]].concat();
                    prop_assert!(
                        whole == bytes || (cut.is_empty() && after == [&bytes[..], b"\n"].concat()),
                        "the file and its copy are not the damaged file"
                    );
                    // And a second open finds the same rows, nothing more to cut.
                    let again = Store::open(&dir, &p).unwrap();
                    prop_assert_eq!(again.rows.len(), kept.len());
                    prop_assert_eq!(torn_copies(&dir).len(), copies.len());
                }
                Err(e) => {
                    let e = e.to_string();
                    prop_assert!(e.contains(&format!("{} line ", path.display())), "{}", e);
                    prop_assert_eq!(std::fs::read(&path).unwrap(), bytes, "a refusal changed the file");
                    prop_assert!(torn_copies(&dir).is_empty());
                }
            }
            std::fs::remove_dir_all(&dir).unwrap();
        }
    }
}
