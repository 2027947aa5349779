//! A shard (what a Ray worker runs) on copies of the driver's files at other paths: the same rows
//! as the local executor, and refusals for a copy whose sha256 differs from the plan's, a key the
//! plan does not hold, and options that do not make the plan.

use bas_eval::campaign::{Key, Row};
use bas_eval::runner::{BackendKind, EvalOptions};
use bas_eval::shard::Shard;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("bas-shard-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        if p.is_file() {
            std::fs::copy(&p, to.join(p.file_name().unwrap())).unwrap();
        }
    }
}

fn strip_latency(mut v: serde_json::Value) -> serde_json::Value {
    v.as_object_mut().unwrap().remove("latency_us");
    v
}

#[test]
fn a_shard_on_copies_gives_the_local_rows_and_refuses_what_the_plan_did_not_name() {
    unsafe_env();
    let options = EvalOptions {
        tasks_dir: root().join("assets/tasks"),
        tasks: vec!["object_milk".into()],
        conditions: vec!["clean".into()],
        arms: vec!["frozen".into(), "core".into()],
        seeds: vec![7],
        episodes: 1,
        carrier: root().join("assets/carrier"),
        checkpoint: root().join("assets/sim-checkpoint"),
        backend: BackendKind::InProcess,
        ..Default::default()
    };
    let exe = Path::new("unused-in-process");
    let stop = AtomicBool::new(false);

    let local_dir = tmp("local");
    let mut local = options.prepare(&local_dir).unwrap();
    local.run(exe, &stop, || {}).unwrap();
    let expected: HashMap<Key, serde_json::Value> = local
        .store
        .rows
        .iter()
        .map(|r| (r.key.clone(), strip_latency(serde_json::to_value(r).unwrap())))
        .collect();
    assert_eq!(expected.len(), 2);

    // The worker's copies sit elsewhere.
    let worker = tmp("worker");
    let (carrier, ckpt, tasks) = (worker.join("c"), worker.join("k"), worker.join("t"));
    copy_dir(&options.carrier, &carrier);
    copy_dir(&options.checkpoint, &ckpt);
    copy_dir(&options.tasks_dir, &tasks);
    let files: HashMap<PathBuf, PathBuf> = [
        (options.carrier.clone(), carrier.clone()),
        (options.checkpoint.clone(), ckpt.clone()),
        (options.tasks_dir.clone(), tasks.clone()),
    ]
    .into();
    let shard = |options: &EvalOptions| Shard {
        plan: local.store.plan.clone(),
        options: options.clone(),
        files: files.clone(),
        services: None,
        workers: 1,
    };
    let keys = local.store.plan.keys();
    let mut got = Vec::new();
    let failure = shard(&options)
        .run(&keys, exe, &stop, |row: Row| {
            got.push(row);
            Ok(())
        })
        .unwrap();
    assert!(failure.is_none());
    assert_eq!(got.len(), 2);
    for r in &got {
        assert_eq!(
            strip_latency(serde_json::to_value(r).unwrap()),
            expected[&r.key],
            "{:?}",
            r.key
        );
    }

    // A key the plan does not hold.
    let mut stray = keys[0].clone();
    stray.episode = 5;
    let e = shard(&options).run(&[stray], exe, &stop, |_| Ok(())).unwrap_err();
    assert!(e.to_string().contains("not one of the plan's episodes"), "{e}");

    // Options that make another plan.
    let other = EvalOptions { episodes: 2, ..options.clone() };
    let e = shard(&other).run(&keys, exe, &stop, |_| Ok(())).unwrap_err();
    assert!(
        e.to_string().contains("do not make the driver's plan")
            && e.to_string().contains("episodes"),
        "{e}"
    );

    // A checkpoint copy with one byte changed.
    let weights = ckpt.join("calibrator.json");
    let mut b = std::fs::read(&weights).unwrap();
    b.push(b'\n');
    std::fs::write(&weights, b).unwrap();
    let e = shard(&options).run(&keys, exe, &stop, |_| Ok(())).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("sha256")
            && msg.contains("refused")
            && msg.contains(&ckpt.display().to_string()),
        "{msg}"
    );
}

/// Mesa's Vulkan loader wants a runtime dir on headless machines.
fn unsafe_env() {
    if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
        // SAFETY: set before any thread of this test starts (the renderer's come later).
        unsafe { std::env::set_var("XDG_RUNTIME_DIR", std::env::temp_dir()) };
    }
}
