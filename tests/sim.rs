//! The `bas sim` commands on the real renderer and physics: PNGs whose mask ids match the scene's
//! objects, an MCAP recording with Foxglove's schemas, the expert's report, and clear errors.

mod support;

use std::process::Command;
use support::still_policy_server;

fn bas(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_bas"))
        .args(args)
        .env("XDG_RUNTIME_DIR", std::env::temp_dir())
        .output()
        .unwrap()
}

fn ok(out: &std::process::Output) -> String {
    assert!(out.status.success(), "bas failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn dir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("bas-sim-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn render_writes_images_whose_mask_ids_are_the_scenes_objects() {
    let out = dir("render");
    ok(&bas(&[
        "sim",
        "render",
        "--task",
        "object_milk",
        "--condition",
        "clutter",
        "--seed",
        "11",
        "--size",
        "224",
        "--out",
        out.to_str().unwrap(),
    ]));
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("info.json")).unwrap()).unwrap();
    let objects = info["objects"].as_array().unwrap();
    assert!(
        objects.iter().any(|o| o["name"].as_str().unwrap().starts_with("clutter_")),
        "clutter objects are in the scene"
    );
    assert!(
        !info["applied"]["changes"].as_array().unwrap().is_empty(),
        "the intervention says what it changed"
    );
    for f in ["rgb.png", "mask.png", "depth.png"] {
        let bytes = std::fs::read(out.join(f)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{f} is a PNG");
    }
    let (mask, w, h) = bas_render::image::read_png_rgb(out.join("mask.png")).unwrap();
    assert_eq!((w, h), (224, 224));
    // Every object's colour in the colourised mask is the colour of its id.
    let colours: std::collections::HashSet<[u8; 3]> =
        mask.chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
    for o in objects {
        let id = o["id"].as_u64().unwrap() as u32;
        let c = bas_render::image::colourise_mask(&[id]);
        assert!(
            colours.contains(&[c[0], c[1], c[2]]),
            "object {} (id {id}) is visible in the mask",
            o["name"]
        );
    }
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn record_writes_an_mcap_of_a_successful_expert_episode() {
    let out = dir("record");
    let mcap = out.join("milk.mcap");
    let text = ok(&bas(&[
        "sim",
        "record",
        "--task",
        "object_milk",
        "--size",
        "64",
        "--out",
        mcap.to_str().unwrap(),
    ]));
    assert!(text.contains("Success"), "{text}");
    let msgs = bas_record::read_json(&mcap).unwrap();
    let count = |topic: &str| msgs.iter().filter(|m| m.0 == topic).count();
    let steps = count("/robot/action");
    assert!(steps > 20, "{steps} actions");
    assert_eq!(count("/camera/agent/rgb"), steps + 1, "one frame per step plus the reset");
    assert_eq!(count("/task/goal_status"), steps + 1);
    let schema = |topic: &str| msgs.iter().find(|m| m.0 == topic).unwrap().1.clone();
    assert_eq!(schema("/camera/agent/rgb"), "foxglove.CompressedImage");
    assert_eq!(schema("/camera/agent/depth"), "foxglove.RawImage");
    assert_eq!(schema("/robot/joint_states"), "foxglove.JointStates");
    let last = msgs.iter().rev().find(|m| m.0 == "/task/goal_status").unwrap();
    assert_eq!(last.3["clean"], true, "the last goal status shows the clean goal reached");
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn bad_tasks_and_conditions_are_named() {
    let e = bas(&["sim", "render", "--task", "object_soda", "--out", "/tmp/x"]);
    assert!(
        !e.status.success() && String::from_utf8_lossy(&e.stderr).contains("no task `object_soda`")
    );
    let e = bas(&["sim", "render", "--condition", "break:colour", "--out", "/tmp/x"]);
    assert!(
        !e.status.success()
            && String::from_utf8_lossy(&e.stderr).contains("unknown break family `colour`")
    );
    let e = bas(&[
        "sim",
        "render",
        "--task",
        "object_milk",
        "--condition",
        "break:subgoal_order",
        "--out",
        "/tmp/x",
    ]);
    assert!(String::from_utf8_lossy(&e.stderr).contains("no subgoal_order break"));
}

#[test]
fn expert_reports_success_per_task() {
    let out = dir("expert");
    let json = out.join("expert.json");
    let text = ok(&bas(&[
        "sim",
        "expert",
        "--task",
        "object_butter",
        "--task",
        "spatial_bowl_next_to_ramekin_on_plate",
        "--episodes",
        "2",
        "--json",
        json.to_str().unwrap(),
    ]));
    assert!(text.contains("object_butter") && text.contains("all:"), "{text}");
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(v["episodes"], 4);
    assert_eq!(v["tasks"].as_array().unwrap().len(), 2);
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn carrier_report_runs_an_openpi_policy_server_in_place_of_the_carrier() {
    let (url, observations) = still_policy_server(4);
    let tasks = dir("remote-policy-tasks");
    std::fs::create_dir_all(&tasks).unwrap();
    let milk = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/tasks/object_milk.toml");
    std::fs::copy(milk, tasks.join("object_milk.toml")).unwrap();
    let json = tasks.join("properties.json");
    let mut args =
        vec!["sim", "carrier-report", "--tasks", tasks.to_str().unwrap(), "--policy", &url];
    args.extend(support::SMALL_POLICY);
    args.extend(["--episodes", "1", "--workers", "1", "--json", json.to_str().unwrap()]);
    let out = bas(&args);
    let text = ok(&out);
    assert!(
        text.contains(&format!("the policy server {url} (32 px, 4 rows, 4 executed)")),
        "{text}"
    );
    // An arm that holds still does neither the task nor its rewording.
    assert!(text.contains("| object_milk | 0% (0/1) | 0% (0/1) |"), "{text}");
    let p: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let breaks = p["tasks"][0]["breaks"].as_array().unwrap();
    assert_eq!(breaks.len(), 2);
    for b in breaks {
        assert_eq!(
            (b["new"]["count"].as_u64(), b["old"]["count"].as_u64()),
            (Some(0), Some(0)),
            "{b}"
        );
    }
    // Four episodes (clean, control, two breaks) of 280 steps, a query every 4: 70 each.
    assert_eq!(observations.load(std::sync::atomic::Ordering::SeqCst), 4 * 70);

    let e = bas(&[
        "sim",
        "carrier-report",
        "--tasks",
        tasks.to_str().unwrap(),
        "--policy",
        "wss://x:1",
    ]);
    assert!(!e.status.success());
    let err = String::from_utf8_lossy(&e.stderr);
    assert!(err.contains("--policy `wss://x:1`: expected ws://HOST:PORT"), "{err}");
}
