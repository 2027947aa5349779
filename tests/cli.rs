//! The `bas` binary end to end: import, synth, train, calibrate, demo, and the errors a user sees.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn bas(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_bas")).args(args).output().expect("run bas")
}

fn ok(args: &[&str]) -> String {
    let o = bas(args);
    assert!(o.status.success(), "bas {args:?} failed:\n{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Runs a command that must fail; returns its stderr.
fn fails(args: &[&str]) -> String {
    let o = bas(args);
    assert!(!o.status.success(), "bas {args:?} should fail");
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("bas-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn fixture(dir: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("crates/bas-core/tests/data/reference").join(dir)
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

#[test]
fn imported_reference_checkpoints_calibrate_to_reference_numbers() {
    for dir in ["step", "chunk"] {
        let t = tmp(&format!("import-{dir}"));
        let f = fixture(dir);
        ok(&[
            "import-reference",
            "--checkpoint",
            s(&f.join("residual_adapter.pt")),
            "--metadata",
            s(&f.join("adapter_metadata.json")),
            "--vocab",
            s(&f.join("vocab.json")),
            "--out",
            s(&t.join("ckpt")),
        ]);
        ok(&[
            "calibrate",
            "--checkpoint",
            s(&t.join("ckpt")),
            "--records",
            s(&f.join("records.json")),
            "--out",
            s(&t.join("out.json")),
        ]);
        let got = json(&t.join("out.json"));
        let want = json(&f.join("expected_calibrated.json"));
        let mut max = 0f64;
        for (g, w) in
            got["records"].as_array().unwrap().iter().zip(want["records"].as_array().unwrap())
        {
            assert_eq!(g["record_id"], w["record_id"]);
            for k in
                ["clean_calibrated_action", "control_calibrated_action", "break_calibrated_action"]
            {
                for (a, b) in g[k].as_array().unwrap().iter().zip(w[k].as_array().unwrap()) {
                    max = max.max((a.as_f64().unwrap() - b.as_f64().unwrap()).abs());
                }
            }
        }
        assert!(max <= 1e-5, "{dir}: max abs difference {max}");
        assert_eq!(got["summary"]["num_records"], 48);
    }
}

#[test]
fn synth_train_calibrate_round_trip() {
    let t = tmp("train");
    let rec = t.join("records.json");
    ok(&["records", "synth", "--out", s(&rec), "--states", "120", "--shape", "oft"]);
    assert!(ok(&["records", "check", s(&rec)]).contains("120 records"));
    let ck = t.join("ckpt");
    ok(&[
        "train",
        "--records",
        s(&rec),
        "--out",
        s(&ck),
        "--epochs",
        "5",
        "--action-dim",
        "7",
        "--encoder",
        "hash",
        "--hash-dim",
        "64",
        "--preset",
        "legacy",
        "--lambda-redirect",
        "0.5",
        "--quiet",
    ]);
    for f in
        ["calibrator.json", "calibrator.safetensors", "history.csv", "history.json", "results.json"]
    {
        assert!(ck.join(f).is_file(), "{f} missing");
    }
    let meta = json(&ck.join("calibrator.json"));
    assert_eq!(meta["encoder"]["id"], "hash");
    assert_eq!(meta["action_dim"], 7);
    assert_eq!(meta["training"]["lambda_redirect"], 0.5);
    assert_eq!(meta["provenance"]["records_sha256"].as_str().unwrap().len(), 64);
    assert_eq!(json(&ck.join("history.json")).as_array().unwrap().len(), 5);
    for mode in ["frozen", "core", "random"] {
        let out = t.join(format!("{mode}.json"));
        ok(&[
            "calibrate",
            "--checkpoint",
            s(&ck),
            "--records",
            s(&rec),
            "--mode",
            mode,
            "--out",
            s(&out),
        ]);
        let v = json(&out);
        assert_eq!(v["records"].as_array().unwrap().len(), 120);
        assert_eq!(v["records"][0]["break_calibrated_action"].as_array().unwrap().len(), 56);
        if mode == "frozen" {
            assert_eq!(
                v["records"][0]["clean_calibrated_action"][0].as_f64().unwrap() as f32,
                json(&rec)[0]["clean_base_action"][0].as_f64().unwrap() as f32
            );
        }
    }
}

#[test]
fn bad_inputs_give_clear_errors() {
    let t = tmp("errors");
    let rec = t.join("records.json");
    ok(&["records", "synth", "--out", s(&rec), "--states", "40"]);
    let ck = t.join("ckpt");
    ok(&["train", "--records", s(&rec), "--out", s(&ck), "--epochs", "2", "--quiet"]);
    let x = t.join("x");
    let train = |extra: &[&str]| {
        let mut a = vec!["train", "--records", s(&rec), "--out", s(&x), "--epochs", "1", "--quiet"];
        a.extend_from_slice(extra);
        fails(&a)
    };
    assert!(train(&["--preset", "paper"]).contains("unknown objective preset `paper`"));
    assert!(train(&["--encoder", "glove"]).contains("unknown encoder `glove`"));
    assert!(train(&["--layout", "rows"]).contains("unknown layout `rows`"));
    assert!(train(&["--lr", "0"]).contains("lr = 0"));
    assert!(train(&["--action-space", "oft_pre_process_action"]).contains("action space `oft_pre_process_action` disagrees with the records' action_space `libero_env`"));

    // NaN is not JSON; the file is named.
    let text = std::fs::read_to_string(&rec).unwrap();
    let nan = t.join("nan.json");
    std::fs::write(&nan, text.replacen("-1.0", "NaN", 1)).unwrap();
    let e = fails(&["records", "check", s(&nan)]);
    assert!(e.contains("nan.json") && e.contains("JSON"), "{e}");
    // A missing field names the record and the field.
    let mut v = json(&rec);
    v[3].as_object_mut().unwrap().remove("break_instruction");
    let missing = t.join("missing.json");
    std::fs::write(&missing, v.to_string()).unwrap();
    let e = fails(&["records", "check", s(&missing)]);
    assert!(e.contains("synth-3") && e.contains("break_instruction"), "{e}");
    // Wrong dims for the checkpoint.
    let mut v = json(&rec);
    for r in v.as_array_mut().unwrap() {
        for k in [
            "clean_base_action",
            "control_base_action",
            "break_base_action",
            "expert_action",
            "break_expert_action",
        ] {
            r[k].as_array_mut().unwrap().pop();
        }
    }
    let short = t.join("short.json");
    std::fs::write(&short, v.to_string()).unwrap();
    let e = fails(&[
        "calibrate",
        "--checkpoint",
        s(&ck),
        "--records",
        s(&short),
        "--out",
        s(&t.join("o.json")),
    ]);
    assert!(e.contains("expected 7") && e.contains("record synth-0"), "{e}");
    // Checkpoint / request mismatches name both values.
    let e = fails(&[
        "calibrate",
        "--checkpoint",
        s(&ck),
        "--records",
        s(&rec),
        "--encoder",
        "minilm",
        "--out",
        s(&t.join("o.json")),
    ]);
    assert!(e.contains("encoder mismatch") && e.contains("`bow`") && e.contains("`minilm`"), "{e}");
    // Every record in another action space (a file that mixes spaces is refused when read).
    let mut v = json(&rec);
    for r in v.as_array_mut().unwrap() {
        r["action_space"] = "oft_pre_process_action".into();
    }
    let other = t.join("other-space.json");
    std::fs::write(&other, v.to_string()).unwrap();
    let e = fails(&[
        "calibrate",
        "--checkpoint",
        s(&ck),
        "--records",
        s(&other),
        "--out",
        s(&t.join("o.json")),
    ]);
    assert!(
        e.contains("action space mismatch")
            && e.contains("libero_env")
            && e.contains("oft_pre_process_action"),
        "{e}"
    );
    assert!(
        fails(&[
            "calibrate",
            "--checkpoint",
            s(&ck),
            "--records",
            s(&rec),
            "--mode",
            "pres",
            "--out",
            s(&t.join("o.json"))
        ])
        .contains("frozen, core or random")
    );
    assert!(
        fails(&[
            "calibrate",
            "--checkpoint",
            s(&t.join("none")),
            "--records",
            s(&rec),
            "--out",
            s(&t.join("o.json"))
        ])
        .contains("calibrator.json")
    );
    assert!(
        fails(&["records", "synth", "--out", s(&t.join("r.json")), "--shape", "huge"])
            .contains("pi05 (10x7)")
    );
}

#[test]
fn demo_prints_the_table() {
    let t = tmp("demo");
    let out = ok(&["demo", "--out", s(&t), "--states", "160", "--sim-episodes", "2"]);
    // The simulated campaign on the stale carrier through `bas serve`: 2 conditions x 3 modes x 2
    // episodes, with what each arm did under the swap, the stalls counted.
    for row in [
        "| frozen |",
        "| core |",
        "| random |",
        "| core + redirect |",
        "12 of 12 episodes",
        "| object_butter | core | break:target_object |",
        "| stall | timeout | ended otherwise |",
        "Paired comparisons",
        "Calibration latency",
    ] {
        assert!(out.contains(row), "{row} missing from:\n{out}");
    }
    for arm in ["frozen", "core", "random"] {
        let line = out
            .lines()
            .find(|l| l.trim_start().starts_with(&format!("{arm} ")) && l.contains("New "))
            .unwrap_or_else(|| panic!("{arm}'s outcome line missing from:\n{out}"));
        // New + Old + Other is every episode of the cell.
        let n: Vec<usize> =
            line.split(|c: char| !c.is_ascii_digit()).filter_map(|w| w.parse().ok()).collect();
        assert_eq!(n[0] + n[1] + n[2], 2, "{line}");
        assert!(n[3] <= n[2], "stalls are among Other: {line}");
    }
}

#[test]
fn every_subcommand_has_help() {
    for sub in [
        &["train"][..],
        &["calibrate"],
        &["import-reference"],
        &["records", "synth"],
        &["records", "check"],
        &["demo"],
    ] {
        let mut a = sub.to_vec();
        a.push("--help");
        assert!(ok(&a).contains("Usage"), "{sub:?}");
    }
}

#[test]
fn latency_bench_writes_the_protocol_json() {
    let t = tmp("latency");
    let out = t.join("lat.json");
    let table = ok(&[
        "bench",
        "latency",
        "--transport",
        "inproc,ipc,websocket,openpi",
        "--chunks",
        "20",
        "--passes",
        "1",
        "--warmup",
        "2",
        "--json",
        s(&out),
    ]);
    assert!(table.contains("| ipc | end_to_end |"), "{table}");
    let v = json(&out);
    assert!(v["end_to_end"]["p50_us"].as_f64().unwrap() > 0.0);
    assert!(
        v["end_to_end"]["p95_us"].as_f64().unwrap() >= v["end_to_end"]["p50_us"].as_f64().unwrap()
    );
    for t in ["inproc", "ipc", "websocket", "openpi"] {
        assert_eq!(v["transports"][t]["end_to_end"]["n"], 20, "{t}");
    }
    assert!(v["transports"]["ipc"]["server"]["p50_us"].as_f64().unwrap() > 0.0);
    assert!(v["ratios"]["websocket_p50_over_ipc_p50"].as_f64().unwrap() > 0.0);
    assert_eq!(v["protocol"]["complete"], false);
    // pres mode sends a probe request per chunk.
    let pres = t.join("pres.json");
    ok(&[
        "bench",
        "latency",
        "--transport",
        "ipc",
        "--mode",
        "pres",
        "--chunks",
        "5",
        "--passes",
        "1",
        "--warmup",
        "1",
        "--image",
        "64",
        "--json",
        s(&pres),
    ]);
    assert!(json(&pres)["transports"]["ipc"]["probe"]["p50_us"].as_f64().unwrap() > 0.0);
    assert!(
        fails(&["bench", "latency", "--transport", "carrier-pigeon"]).contains("unknown transport")
    );
    // At a cadence every transport (openpi-client included) is reported beside the trivial
    // operation after the same sleep, and what it adds over it.
    let paced = t.join("paced.json");
    let table = ok(&[
        "bench",
        "latency",
        "--transport",
        "floor,inproc,ipc,openpi",
        "--chunks",
        "4",
        "--passes",
        "1",
        "--warmup",
        "1",
        "--period-ms",
        "5",
        "--json",
        s(&paced),
    ]);
    assert!(table.contains("| ipc | added over the trivial op |"), "{table}");
    let v = json(&paced);
    assert_eq!(v["protocol"]["period_ms"], 5.0);
    for t in ["inproc", "ipc", "openpi"] {
        assert_eq!(v["transports"][t]["trivial_after_sleep"]["n"], 4, "{t}");
        assert!(v["transports"][t]["added_over_trivial_p50_us"].is_number(), "{t}");
        // Divided by the floor measured in the same run: a pipe round trip to another process.
        let r = &v["ratios"][format!("{t}_added_p50_over_floor_p50")];
        assert!(r.as_f64().is_some_and(|r| r.is_finite() && r > 0.0), "{t}: {r}");
    }
    assert_eq!(v["transports"]["floor"]["end_to_end"]["n"], 4);
    assert!(v["transports"]["floor"]["end_to_end"]["p50_us"].as_f64().unwrap() > 1.0);
    assert!(fails(&["bench", "latency", "--period-ms", "0"]).contains("--period-ms 0"));
}

#[test]
fn piper_frames_decode_and_encode_like_can_utils() {
    let out = ok(&[
        "piper",
        "decode",
        "2A5#0001E240FFF6050F",
        "471#0702000000000000",
        "2A1#EEEEEEEEEEEEFFFF",
    ]);
    assert!(out.contains("\"Joints\"") && out.contains("\"pair\":0"), "{out}");
    assert!(out.contains("\"Enable\":{\"motor\":7,\"enable\":true}"), "{out}");
    assert!(out.contains("\"Unknown\":238"), "unknown enum values decode: {out}");
    let enc = ok(&[
        "piper",
        "encode",
        r#"{"Enable":{"motor":7,"enable":true}}"#,
        r#"{"JointTarget":{"pair":0,"a":0.2154574,"b":-0.0000174533}}"#,
    ]);
    assert_eq!(enc.lines().collect::<Vec<_>>(), ["471#0702000000000000", "155#00003039FFFFFFFF"]);
    assert!(fails(&["piper", "decode", "2A5#0001"]).contains("2 data bytes, expected 8"));
    assert!(
        fails(&[
            "piper",
            "encode",
            r#"{"GripperCtrl":{"stroke_m":0.5,"torque_nm":1,"enable":"Enable","set_zero":false}}"#
        ])
        .contains("gripper stroke = 0.5")
    );
    assert!(fails(&["piper", "encode", "{nope}"]).contains("is not a message"));
    assert!(fails(&["piper", "decode", "--firmware", "x", "2A5#00"]).contains("firmware `x`"));
}
