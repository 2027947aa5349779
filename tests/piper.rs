//! The driver against the emulator running as its own process, over the cross-process virtual
//! bus: start-up, streaming, watchdog quick stop, limit refusals, e-stop, bus-off recovery; and
//! the `bas piper` commands (status, enable, disable, home, run with recording and calibration
//! through a real `bas serve`, inject).

use bas_piper::bus::{CanBus, VirtualBus};
use bas_piper::codec::{Codec, Message, StopAction};
use bas_piper::driver::{Driver, DriverConfig, DriverError};
use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A `bas` child process, started when its log says `ready`, killed on drop.
struct Process(Child);

impl Process {
    fn start(args: &[&str], ready: &str) -> Process {
        let mut c = Command::new(env!("CARGO_BIN_EXE_bas"))
            .args(args)
            .env("RUST_LOG", "info")
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let mut lines = BufReader::new(c.stderr.take().unwrap()).lines();
        assert!(lines.any(|l| l.is_ok_and(|l| l.contains(ready))), "{args:?} did not start");
        std::thread::spawn(move || for _ in lines {});
        Process(c)
    }
}

impl Drop for Process {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

struct Emulator;

impl Emulator {
    /// `bas piper emulate` on `bus`.
    fn start(bus: &str, extra: &[&str]) -> Process {
        Process::start(&[&["piper", "emulate", "--bus", bus], extra].concat(), "emulating")
    }
}

struct Serve;

impl Serve {
    /// `bas serve` of the embedded checkpoint on `service`.
    fn start(service: &str, residual_scale: &str) -> Process {
        Process::start(
            &["serve", "--service", service, "--residual-scale", residual_scale],
            "serving",
        )
    }
}

fn bus_name(test: &str) -> String {
    format!("test-{}-{test}", std::process::id())
}

/// Waits on `sniffer` for a frame matching `pred`; returns when it came.
fn wait_for(
    sniffer: &mut VirtualBus,
    timeout: Duration,
    pred: impl Fn(&Message) -> bool,
) -> Option<Instant> {
    let codec = Codec::default();
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if let Ok(Some(r)) = sniffer.recv_timeout(Duration::from_millis(5))
            && codec.decode(&r.frame).is_ok_and(|m| pred(&m))
        {
            return Some(r.at);
        }
    }
    None
}

/// A refused plan sends no enable, mode or target in the next 300 ms.
fn assert_nothing_sent(sniffer: &mut VirtualBus) {
    let sent = wait_for(sniffer, Duration::from_millis(300), |m| {
        matches!(m, Message::Enable { .. } | Message::JointTarget { .. } | Message::Mode(_))
    });
    assert!(sent.is_none(), "the refused plan sent an enable or a target");
}

/// The driver with its defaults on `bus`, started up.
fn start_driver(bus: &str) -> Driver {
    Driver::start(Box::new(VirtualBus::open(bus).unwrap()), DriverConfig::default())
        .expect("start-up")
}

fn quick_stop(m: &Message) -> bool {
    matches!(m, Message::MotionCtrl1 { stop: StopAction::QuickStop, .. })
}

#[test]
fn start_up_streaming_watchdog_and_refusals() {
    let name = bus_name("main");
    let _emu = Emulator::start(&name, &[]);
    let mut sniffer = VirtualBus::open(&name).unwrap();
    let driver = start_driver(&name);
    let s = driver.state();
    assert_eq!(s.firmware.as_deref(), Some("S-V1.8-2"));
    // The arm reports 0.1-degree steps: its 179.9 deg is tighter than the project's 3.14 rad and wins.
    assert_eq!(s.limits[1].0, 0.0);
    let sheet = bas_piper::emulator::SHEET_LIMITS[1].1;
    assert!(s.limits[1].1 < sheet && s.limits[1].1 > sheet - 0.001, "{:?}", s.limits[1]);

    // Streaming: a target held for a second is reached under the velocity limit.
    let goal = [0.3, 0.6, -0.5, 0.2, -0.1, 0.4];
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_millis(1000) {
        driver.set_target(goal, 0.02).unwrap();
        std::thread::sleep(Duration::from_millis(5));
    }
    let s = driver.state();
    for j in 0..6 {
        assert!(
            (s.joints_rad[j] - goal[j]).abs() < 1e-2,
            "joint {}: {} vs {}",
            j + 1,
            s.joints_rad[j],
            goal[j]
        );
    }
    assert!(s.enabled.iter().all(|&e| e) && s.joints_age_s.unwrap() < 0.05);
    let mut late = s.lateness_us.clone();
    late.sort_by(f64::total_cmp);
    eprintln!(
        "200 Hz loop lateness p50 {:.0} us, p99 {:.0} us over {} cycles",
        late[late.len() / 2],
        late[late.len() * 99 / 100],
        late.len()
    );

    // Limits, NaN and the gripper range are refused with the reason.
    assert!(matches!(
        driver.set_target([0.0, -0.5, -0.5, 0.0, 0.0, 0.0], 0.0),
        Err(DriverError::Limit { joint: 2, .. })
    ));
    assert!(matches!(
        driver.set_target([f64::NAN, 0.5, -0.5, 0.0, 0.0, 0.0], 0.0),
        Err(DriverError::NonFinite { .. })
    ));
    assert!(matches!(driver.set_target(goal, 0.1), Err(DriverError::GripperLimit { .. })));
    assert!(driver.state().health.refusals >= 3);

    // Watchdog: no new target -> quick stop within twice its 100 ms.
    let last = Instant::now();
    driver.set_target(goal, 0.02).unwrap();
    let stop_at =
        wait_for(&mut sniffer, Duration::from_secs(1), quick_stop).expect("watchdog quick stop");
    let after = stop_at.saturating_duration_since(last);
    eprintln!(
        "watchdog quick stop {} ms after the last target (timeout 100 ms)",
        after.as_millis()
    );
    assert!(after >= Duration::from_millis(100), "quick stop came before the timeout: {after:?}");
    assert!(driver.state().quick_stopped && driver.state().health.watchdog_trips == 1);

    // A new target resumes (re-enable, then streaming).
    driver.set_target(goal, 0.02).unwrap();
    assert!(
        wait_for(&mut sniffer, Duration::from_millis(500), |m| matches!(
            m,
            Message::Enable { motor: 7, enable: true }
        ))
        .is_some()
    );

    // E-stop: quick stop and refusal.
    driver.estop();
    assert!(wait_for(&mut sniffer, Duration::from_millis(500), quick_stop).is_some());
    assert!(matches!(driver.set_target(goal, 0.02), Err(DriverError::EStopped)));
    driver.release_estop();
    driver.shutdown();
}

#[test]
fn bus_off_is_recovered() {
    let name = bus_name("busoff");
    let _emu = Emulator::start(&name, &[]);
    let driver = start_driver(&name);
    let out = bas(&["piper", "inject", "--bus", &format!("virtual:{name}"), "bus-off"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    std::thread::sleep(Duration::from_millis(300));
    let s = driver.state();
    assert!(s.health.bus_off_recoveries >= 1, "{:?}", s.health);
    assert!(
        s.joints_age_s.unwrap() < 0.1,
        "feedback flows again after the restart (age {:?})",
        s.joints_age_s
    );
}

#[test]
fn start_up_refuses_nonsense_limits_and_a_silent_bus() {
    let name = bus_name("nonsense");
    let _emu = Emulator::start(&name, &["--nonsense-limits"]);
    let e = Driver::start(Box::new(VirtualBus::open(&name).unwrap()), DriverConfig::default())
        .err()
        .expect("must refuse");
    assert!(
        matches!(e, DriverError::NonsenseLimits(_)) && e.to_string().contains("ex-leader"),
        "{e}"
    );
    let silent = bus_name("silent");
    let cfg =
        DriverConfig { feedback_timeout: Duration::from_millis(200), ..DriverConfig::default() };
    let e = Driver::start(Box::new(VirtualBus::open(&silent).unwrap()), cfg)
        .err()
        .expect("no feedback");
    assert!(matches!(e, DriverError::NoFeedback { .. }) && e.to_string().contains("leader"), "{e}");
}

#[test]
fn chunk_executor_plays_chunks_and_counts_underruns() {
    use bas_piper::executor::{ChunkExecutor, ExecReport, JointChunk};
    let name = bus_name("exec");
    let _emu = Emulator::start(&name, &[]);
    let driver = start_driver(&name);
    let chunk = |k: usize| -> JointChunk {
        (0..10).map(|t| [0.01 * (k * 10 + t) as f64, 0.5, -0.5, 0.0, 0.0, 0.0, 0.02]).collect()
    };
    // All chunks ready: no underrun, 5 of 10 rows each.
    let (tx, rx) = std::sync::mpsc::channel();
    for k in 0..4 {
        tx.send(chunk(k)).unwrap();
    }
    drop(tx);
    let exec = ChunkExecutor { driver: &driver, control_hz: 50.0, execute_rows: Some(5) };
    let r = exec.run(&rx).unwrap();
    assert_eq!((r.chunks, r.commands, r.underruns), (4, 20, 0));
    let (p50, p95) = ExecReport::p50_p95(&r.lateness_us);
    eprintln!("executor at 50 Hz: command lateness p50 {p50:.0} us, p95 {p95:.0} us");
    // A producer slower than the chunks: every chunk after the first is an underrun.
    let (tx, rx) = std::sync::mpsc::channel();
    let producer = std::thread::spawn(move || {
        for k in 0..3 {
            tx.send(chunk(k)).unwrap();
            std::thread::sleep(Duration::from_millis(200)); // 5 rows at 50 Hz last 100 ms
        }
    });
    let r = exec.run(&rx).unwrap();
    producer.join().unwrap();
    assert_eq!((r.chunks, r.underruns), (3, 2));
    assert!(r.chunk_wait_us.iter().all(|&w| w > 50_000.0), "{:?}", r.chunk_wait_us);
    // A pipelined producer: each chunk made while the previous chunk's last row runs (5 ms into
    // its 20 ms) is on time, not an underrun.
    let (tx, rx) = std::sync::mpsc::channel();
    let (last_tx, last_rx) = std::sync::mpsc::channel::<()>();
    tx.send(chunk(0)).unwrap();
    let producer = std::thread::spawn(move || {
        for k in 1..4 {
            last_rx.recv().unwrap();
            std::thread::sleep(Duration::from_millis(5));
            tx.send(chunk(k)).unwrap();
        }
    });
    let mut rows = 0;
    let r = exec
        .run_observed(&rx, |_| {
            rows += 1;
            if rows % 5 == 0 {
                let _ = last_tx.send(());
            }
        })
        .unwrap();
    producer.join().unwrap();
    assert_eq!((r.chunks, r.commands, r.underruns), (4, 20, 0));
    assert_eq!(
        driver.state().health.watchdog_trips,
        0,
        "holding the last target keeps the watchdog quiet"
    );
    // Closed loop: each row becomes its target only when its deadline comes, from the joints the
    // driver measures then (here: 0.05 rad past them on joint 1, so the arm keeps walking).
    let (tx, rx) = std::sync::mpsc::channel::<Vec<f64>>();
    tx.send(vec![0.05; 5]).unwrap();
    tx.send(vec![0.05; 5]).unwrap();
    drop(tx);
    let mut made = Vec::new();
    let mut sent = Vec::new();
    let target = |step: &f64| {
        let (j, g) = driver.joints();
        made.push(j[0]);
        [j[0] + step, j[1], j[2], j[3], j[4], j[5], g]
    };
    let r = exec.run_closed_loop(&rx, target, |s| sent.push(s.row[0])).unwrap();
    assert_eq!((r.chunks, r.commands), (2, 10));
    assert_eq!(sent.len(), 10);
    for (k, (m, s)) in made.iter().zip(&sent).enumerate() {
        assert!((s - m - 0.05).abs() < 1e-12, "row {k}: sent {s}, measured {m} just before");
    }
    assert!(made[9] > made[0] + 0.1, "the arm followed the rows: {made:?}");
}

fn bas(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_bas")).args(args).output().unwrap()
}

fn json_of(out: &std::process::Output) -> serde_json::Value {
    assert!(out.status.success(), "bas failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)))
}

fn enabled(v: &serde_json::Value) -> Vec<bool> {
    v["enabled"].as_array().unwrap().iter().map(|b| b.as_bool().unwrap()).collect()
}

#[test]
fn cli_status_enable_disable_home() {
    let name = bus_name("cli");
    let bus = format!("virtual:{name}");
    let _emu = Emulator::start(&name, &[]);
    let s = json_of(&bas(&["piper", "status", "--bus", &bus]));
    assert_eq!(s["state"]["firmware"], "S-V1.8-2");
    let lim: Vec<f64> =
        s["arm_limits"][0].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert!(
        (lim[0] + 2.618).abs() < 2e-3 && (lim[1] - 2.618).abs() < 2e-3,
        "the arm's own 0x473 reply, in 0.1 degree steps: {lim:?}"
    );
    assert!(s["state"]["joints_age_s"].as_f64().unwrap() < 0.1, "{s}");
    assert_eq!(enabled(&s["state"]), [false; 6], "status does not enable");

    let e = json_of(&bas(&["piper", "enable", "--bus", &bus]));
    assert_eq!(enabled(&e), [true; 6]);
    let refused = bas(&["piper", "disable", "--bus", &bus]);
    assert!(
        !refused.status.success()
            && String::from_utf8_lossy(&refused.stderr).contains("--arm-is-supported")
    );
    assert_eq!(
        enabled(&json_of(&bas(&["piper", "status", "--bus", &bus]))["state"]),
        [true; 6],
        "a refused disable sends nothing"
    );
    let d = json_of(&bas(&["piper", "disable", "--bus", &bus, "--arm-is-supported"]));
    assert_eq!(enabled(&d), [false; 6]);

    let h = json_of(&bas(&[
        "piper",
        "home",
        "--bus",
        &bus,
        "--pose",
        "0.2,0.5,-0.4,0,0.1,0",
        "--tolerance",
        "0.005",
    ]));
    let j: Vec<f64> =
        h["joints_rad"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    for (a, b) in j.iter().zip([0.2, 0.5, -0.4, 0.0, 0.1, 0.0]) {
        assert!((a - b).abs() <= 0.006, "{j:?}");
    }
    let bad = bas(&["piper", "home", "--bus", &bus, "--pose", "0,9,0,0,0,0"]);
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("joint 2 target 9"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
}

fn write_chunks(dir: &std::path::Path, chunks: &[Vec<[f64; 7]>]) -> std::path::PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let p = dir.join("chunks.json");
    std::fs::write(&p, serde_json::to_string(chunks).unwrap()).unwrap();
    p
}

#[test]
fn cli_run_records_mcap_and_calibrates_through_the_service() {
    let name = bus_name("run");
    let bus = format!("virtual:{name}");
    let dir = std::env::temp_dir().join(format!("bas-piper-run-{}", std::process::id()));
    let _emu = Emulator::start(&name, &[]);
    // 4 chunks of 10 rows, a slow sweep of joint 1 from a mid-range pose; each chunk starts where
    // the 5 rows executed of the one before end (a jump there is refused as too fast).
    let chunks: Vec<Vec<[f64; 7]>> = (0..4)
        .map(|k| {
            (0..10).map(|t| [0.005 * (k * 5 + t) as f64, 1.2, -1.2, 0.0, 0.0, 0.0, 0.035]).collect()
        })
        .collect();
    let file = write_chunks(&dir, &chunks);
    let mcap = dir.join("run.mcap");
    let r = json_of(&bas(&[
        "piper",
        "run",
        "--bus",
        &bus,
        "--chunks",
        file.to_str().unwrap(),
        "--control-hz",
        "50",
        "--execute-rows",
        "5",
        "--record",
        mcap.to_str().unwrap(),
    ]));
    assert_eq!(
        (r["chunks"].as_u64(), r["commands"].as_u64(), r["underruns"].as_u64()),
        (Some(4), Some(20), Some(0)),
        "{r}"
    );
    assert_eq!(r["watchdog_trips"], 0);
    let msgs = bas_record::read_json(&mcap).unwrap();
    let topic = |t: &str| msgs.iter().filter(|m| m.0 == t).collect::<Vec<_>>();
    let (cmds, states, timing) =
        (topic("/piper/command"), topic("/piper/joint_states"), topic("/piper/timing"));
    assert_eq!((cmds.len(), states.len(), timing.len()), (20, 20, 20));
    assert_eq!(states[0].1, "foxglove.JointStates");
    // Command 7 is chunk 1's row 2 (5 rows executed per chunk), exactly as in the file.
    assert_eq!(cmds[7].3["chunk"], 1);
    assert_eq!(cmds[7].3["joints_rad"][0].as_f64().unwrap(), chunks[1][2][0]);
    assert!(states.windows(2).all(|w| w[0].2 <= w[1].2), "log times ascend");
    // The emulated arm follows: the last measured joint 1 is near the last command.
    let last = states.last().unwrap().3["joints"][0]["position"].as_f64().unwrap();
    assert!((last - chunks[3][4][0]).abs() < 0.05, "measured {last}");

    // The same chunks, each calibrated through a real `bas serve` (the embedded checkpoint).
    let service = format!("bastest/{}/piper", std::process::id());
    let serve = Serve::start(&service, "0.05");
    let mcap2 = dir.join("calibrated.mcap");
    let out = bas(&[
        "piper",
        "run",
        "--bus",
        &bus,
        "--chunks",
        file.to_str().unwrap(),
        "--control-hz",
        "50",
        "--execute-rows",
        "5",
        "--record",
        mcap2.to_str().unwrap(),
        "--service",
        &service,
        "--instruction",
        "pick up the milk and place it in the basket",
    ]);
    drop(serve);
    let r = json_of(&out);
    assert_eq!(r["commands"], 20);
    assert!(r["calibrate_p50_us"].as_f64().unwrap() > 0.0, "{r}");
    let cal = bas_record::read_json(&mcap2).unwrap();
    let cal_cmds: Vec<_> = cal.iter().filter(|m| m.0 == "/piper/command").collect();
    let moved =
        cal_cmds.iter().zip(&cmds).filter(|(a, b)| a.3["joints_rad"] != b.3["joints_rad"]).count();
    assert!(moved > 0, "calibration changed the commands");
    let max_change = cal_cmds
        .iter()
        .zip(&cmds)
        .flat_map(|(a, b)| {
            (0..6).map(move |j| {
                (a.3["joints_rad"][j].as_f64().unwrap() - b.3["joints_rad"][j].as_f64().unwrap())
                    .abs()
            })
        })
        .fold(0.0, f64::max);
    assert!(
        max_change <= 0.35 * 0.05 + 1e-6,
        "bounded by delta_scale x residual_scale: {max_change}"
    );

    // Bad files are refused before the arm moves, naming what is wrong.
    std::fs::write(dir.join("bad.json"), "[[[0,0,0,0,0,0]]]").unwrap();
    let bad =
        bas(&["piper", "run", "--bus", &bus, "--chunks", dir.join("bad.json").to_str().unwrap()]);
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("chunk 0 row 0 has 6 values, expected 7"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn cli_run_at_its_defaults_never_trips_the_watchdog_and_refuses_bad_plans_before_moving() {
    // At --control-hz 10 a target comes every 100 ms, exactly the old fixed
    // watchdog, which then tripped 1-11 times in a 6 s run while the run still exited 0.
    let name = bus_name("defaults");
    let bus = format!("virtual:{name}");
    let dir = std::env::temp_dir().join(format!("bas-piper-defaults-{}", std::process::id()));
    let _emu = Emulator::start(&name, &[]);
    // 3 chunks x 10 rows at 10 Hz: 3 s of motion, 0.02 rad per row (0.2 rad/s).
    let chunks: Vec<Vec<[f64; 7]>> = (0..3)
        .map(|k| {
            (0..10).map(|t| [0.02 * (k * 10 + t) as f64, 1.2, -1.2, 0.0, 0.0, 0.0, 0.035]).collect()
        })
        .collect();
    let file = write_chunks(&dir, &chunks);
    let r = json_of(&bas(&["piper", "run", "--bus", &bus, "--chunks", file.to_str().unwrap()]));
    assert_eq!(r["commands"], 30, "{r}");
    assert_eq!(r["watchdog_trips"], 0, "{r}");
    assert_eq!(r["watchdog_ms"], 300, "three periods at 10 Hz: {r}");

    // A watchdog the control rate cannot hold is refused.
    let out = bas(&[
        "piper",
        "run",
        "--bus",
        &bus,
        "--chunks",
        file.to_str().unwrap(),
        "--watchdog-ms",
        "150",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success()
            && err.contains("--watchdog-ms 150 cannot hold")
            && err.contains("at least 200 ms"),
        "{err}"
    );

    // One bad row in the last chunk: refused whole, and nothing reaches the bus.
    let mut bad = chunks.clone();
    bad[2][7][1] = 4.0;
    let bad_file = dir.join("bad-row.json");
    std::fs::write(&bad_file, serde_json::to_string(&bad).unwrap()).unwrap();
    let mut sniffer = VirtualBus::open(&name).unwrap();
    let out = bas(&["piper", "run", "--bus", &bus, "--chunks", bad_file.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("refusing the plan before the arm moves: chunk 2 row 7: joint 2 target 4.0000 rad is outside its limits"), "{err}");
    assert_nothing_sent(&mut sniffer);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn cli_run_turns_end_effector_chunks_into_joint_targets_and_refuses_unreachable_ones_before_enabling()
 {
    // LIBERO-style 7-D end-effector deltas (what a VLA and the simulator's
    // carrier emit) on the arm, through bas_piper::ee's IK, the same definition the simulator uses.
    use bas_piper::kinematics::Kinematics;
    use glam::DVec3;
    let name = bus_name("ee");
    let bus = format!("virtual:{name}");
    let dir = std::env::temp_dir().join(format!("bas-piper-ee-{}", std::process::id()));
    let _emu = Emulator::start(&name, &[]);
    // The arm's zero pose is singular (wrist aligned); start from the simulator's ready pose.
    let ready = "0,1.2,-0.6,0,1.0,0";
    let home = bas(&["piper", "home", "--bus", &bus, "--pose", ready, "--tolerance", "0.002"]);
    assert!(home.status.success(), "{}", String::from_utf8_lossy(&home.stderr));
    // 3 chunks of 8 rows, 4 executed each: 1 cm per row forward, then 1 cm right and 0.5 cm down,
    // the gripper closing on the last chunk.
    let rows = |a: [f64; 7]| vec![a; 8];
    let chunks = vec![
        rows([0.2, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]),
        rows([0.0, 0.2, -0.1, 0.0, 0.0, 0.0, -1.0]),
        rows([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
    ];
    let file = write_chunks(&dir, &chunks);
    let mcap = dir.join("ee.mcap");
    let r = json_of(&bas(&[
        "piper",
        "run",
        "--bus",
        &bus,
        "--chunks",
        file.to_str().unwrap(),
        "--action-space",
        "ee_delta",
        "--execute-rows",
        "4",
        "--record",
        mcap.to_str().unwrap(),
    ]));
    assert_eq!(r["action_space"], "ee_delta", "{r}");
    assert_eq!((r["commands"].as_u64(), r["watchdog_trips"].as_u64()), (Some(12), Some(0)), "{r}");
    let msgs = bas_record::read_json(&mcap).unwrap();
    let joints_of = |m: &(String, String, u64, serde_json::Value), key: &str| -> [f64; 6] {
        std::array::from_fn(|j| match key {
            "joints" => m.3["joints"][j]["position"].as_f64().unwrap(),
            _ => m.3[key][j].as_f64().unwrap(),
        })
    };
    let cmds: Vec<_> = msgs.iter().filter(|m| m.0 == "/piper/command").collect();
    let k = Kinematics::piper();
    let start = k.tcp_pose(&[0.0, 1.2, -0.6, 0.0, 1.0, 0.0]).0;
    // Every commanded TCP is the start plus the executed deltas so far (0.05 m per unit).
    for (i, c) in cmds.iter().enumerate() {
        let (chunk, row) = (i / 4, i % 4 + 1);
        let moved = match chunk {
            0 => DVec3::new(0.01 * row as f64, 0.0, 0.0),
            1 => DVec3::new(0.04, 0.01 * row as f64, -0.005 * row as f64),
            _ => DVec3::new(0.04, 0.04, -0.02),
        };
        let at = k.tcp_pose(&joints_of(c, "joints_rad")).0;
        assert!((at - start - moved).length() < 0.005, "command {i}: {at} vs {}", start + moved);
    }
    assert_eq!(cmds[11].3["gripper_m"].as_f64().unwrap(), 0.0, "+1 closes");
    assert!((cmds[0].3["gripper_m"].as_f64().unwrap() - 0.07).abs() < 1e-9, "-1 opens");
    // The emulated arm followed: its measured TCP ends near the last commanded one.
    let states: Vec<_> = msgs.iter().filter(|m| m.0 == "/piper/joint_states").collect();
    let end = k.tcp_pose(&joints_of(states.last().unwrap(), "joints")).0;
    assert!((end - start - DVec3::new(0.04, 0.04, -0.02)).length() < 0.01, "measured TCP {end}");

    // The same chunks calibrated through `bas serve` in the end-effector space (residual scale
    // 1: at most 0.35 units, 1.75 cm, per coordinate and row), then planned one by one.
    let service = format!("bastest/{}/piper-ee", std::process::id());
    let serve = Serve::start(&service, "1");
    let mcap2 = dir.join("ee-calibrated.mcap");
    let home = bas(&["piper", "home", "--bus", &bus, "--pose", ready, "--tolerance", "0.002"]);
    assert!(home.status.success(), "{}", String::from_utf8_lossy(&home.stderr));
    let r = json_of(&bas(&[
        "piper",
        "run",
        "--bus",
        &bus,
        "--chunks",
        file.to_str().unwrap(),
        "--action-space",
        "ee_delta",
        "--execute-rows",
        "4",
        "--record",
        mcap2.to_str().unwrap(),
        "--service",
        &service,
        "--instruction",
        "pick up the milk and place it in the basket",
    ]));
    drop(serve);
    assert_eq!((r["commands"].as_u64(), r["watchdog_trips"].as_u64()), (Some(12), Some(0)), "{r}");
    assert!(r["calibrate_p50_us"].as_f64().unwrap() > 0.0, "{r}");
    let cal = bas_record::read_json(&mcap2).unwrap();
    let cal_cmds: Vec<_> = cal.iter().filter(|m| m.0 == "/piper/command").collect();
    let mut most = 0.0f64;
    for (i, (a, b)) in cal_cmds.iter().zip(&cmds).enumerate() {
        let (pa, pb) =
            (k.tcp_pose(&joints_of(a, "joints_rad")).0, k.tcp_pose(&joints_of(b, "joints_rad")).0);
        // Home's 2 mrad tolerance moves the start by about 1 mm; the IK ends within 5 mm.
        let bound = (i + 1) as f64 * 0.35 * 0.05 * 3f64.sqrt() + 0.007;
        assert!((pa - pb).length() < bound, "command {i}: {pa} vs {pb}");
        most = most.max((pa - pb).length());
    }
    assert!(most > 0.003, "calibration moved the end-effector targets: at most {most} m");

    // Reaching out 5 cm per row runs out of reach within the first chunk: refused before the arm is
    // enabled, with the chunk, the row and the target named; nothing reaches the bus.
    let far = write_chunks(&dir.join("far"), &vec![rows([1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]); 3]);
    let mut sniffer = VirtualBus::open(&name).unwrap();
    let out = bas(&[
        "piper",
        "run",
        "--bus",
        &bus,
        "--chunks",
        far.to_str().unwrap(),
        "--action-space",
        "ee_delta",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success()
            && err.contains("end-effector chunks, planned from where the arm is")
            && err.contains("refusing the plan before the arm moves: chunk 0 row ")
            && err.contains("out of reach"),
        "{err}"
    );
    assert_nothing_sent(&mut sniffer);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_driver_moves_the_physics_backed_arm_through_a_calibrated_chunk_an_estop_and_bus_off() {
    // The emulator's set point drives bas-sim's Rapier arm (object_milk's
    // scene), so the measured joints are a servoed body's, not the targets echoed back.
    use bas_piper::kinematics::Kinematics;
    let name = bus_name("physics");
    let bus = format!("virtual:{name}");
    let dir = std::env::temp_dir().join(format!("bas-piper-physics-{}", std::process::id()));
    let _emu = Emulator::start(&name, &["--physics", "object_milk"]);
    let ready = [0.0, 1.2, -0.6, 0.0, 1.0, 0.0];
    let status = json_of(&bas(&["piper", "status", "--bus", &bus]));
    let at = |v: &serde_json::Value| -> [f64; 6] {
        std::array::from_fn(|j| v["state"]["joints_rad"][j].as_f64().unwrap())
    };
    let start = at(&status);
    assert!(start.iter().zip(ready).all(|(a, b)| (a - b).abs() < 0.03), "{start:?}");
    assert!(status["state"]["gripper_m"].as_f64().unwrap() > 0.06, "open: {status}");

    // A calibrated end-effector plan: 4 cm forward, then 4 cm down, through `bas serve`.
    let chunks = vec![
        vec![[0.2, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]; 8],
        vec![[0.0, 0.0, -0.2, 0.0, 0.0, 0.0, -1.0]; 8],
    ];
    let file = write_chunks(&dir, &chunks);
    let service = format!("bastest/{}/piper-physics", std::process::id());
    let serve = Serve::start(&service, "0.05");
    let mcap = dir.join("physics.mcap");
    let r = json_of(&bas(&[
        "piper",
        "run",
        "--bus",
        &bus,
        "--chunks",
        file.to_str().unwrap(),
        "--action-space",
        "ee_delta",
        "--execute-rows",
        "4",
        "--service",
        &service,
        "--instruction",
        "pick up the milk and place it in the basket",
        "--record",
        mcap.to_str().unwrap(),
    ]));
    drop(serve);
    assert_eq!((r["commands"].as_u64(), r["watchdog_trips"].as_u64()), (Some(8), Some(0)), "{r}");
    assert_eq!(r["refusals"], 0, "{r}");
    let cmds: Vec<_> = bas_record::read_json(&mcap)
        .unwrap()
        .into_iter()
        .filter(|m| m.0 == "/piper/command")
        .collect();
    let last: [f64; 6] = std::array::from_fn(|j| cmds[7].3["joints_rad"][j].as_f64().unwrap());
    let k = Kinematics::piper();
    let (commanded, began) = (k.tcp_pose(&last).0, k.tcp_pose(&start).0);
    assert!(
        (commanded - began - glam::DVec3::new(0.04, 0.0, -0.04)).length() < 0.01,
        "{commanded}"
    );
    // The servoed arm got there: measured TCP within 1 cm of the commanded one.
    std::thread::sleep(Duration::from_millis(300));
    let measured = k.tcp_pose(&at(&json_of(&bas(&["piper", "status", "--bus", &bus])))).0;
    assert!((measured - commanded).length() < 0.01, "measured {measured} vs {commanded}");

    // The driver in this process: a joint move, an e-stop that holds, bus-off, then a move again.
    let mut sniffer = VirtualBus::open(&name).unwrap();
    let driver = start_driver(&name);
    let (here, _) = driver.joints();
    let stream = |goal: [f64; 6], ms: u64| {
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_millis(ms) {
            driver.set_target(goal, 0.07).unwrap();
            std::thread::sleep(Duration::from_millis(5));
        }
    };
    let mut goal = here;
    goal[0] += 0.15;
    stream(goal, 800);
    let (moved, _) = driver.joints();
    assert!((moved[0] - goal[0]).abs() < 0.02, "joint 1 at {} for {}", moved[0], goal[0]);
    driver.estop();
    assert!(wait_for(&mut sniffer, Duration::from_millis(500), quick_stop).is_some());
    assert!(matches!(driver.set_target(here, 0.07), Err(DriverError::EStopped)));
    std::thread::sleep(Duration::from_millis(300));
    let (held, _) = driver.joints();
    assert!(held.iter().zip(moved).all(|(a, b)| (a - b).abs() < 0.01), "held {held:?}");
    driver.release_estop();
    let out = bas(&["piper", "inject", "--bus", &bus, "bus-off"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    std::thread::sleep(Duration::from_millis(300));
    assert!(driver.state().health.bus_off_recoveries >= 1, "{:?}", driver.state().health);
    stream(here, 1000);
    let (back, _) = driver.joints();
    assert!((back[0] - here[0]).abs() < 0.02, "joint 1 back at {} for {}", back[0], here[0]);
    driver.shutdown();
    let _ = std::fs::remove_dir_all(&dir);
}

/// Reads away every frame `sniffer` holds.
fn drain(sniffer: &mut VirtualBus) {
    while let Ok(Some(_)) = sniffer.recv_timeout(Duration::ZERO) {}
}

/// Sends `signal` (STOP, CONT, KILL) to a child process.
fn signal(p: &Process, signal: &str) {
    let ok = Command::new("kill").args([&format!("-{signal}"), &p.0.id().to_string()]).status();
    assert!(ok.is_ok_and(|s| s.success()), "kill -{signal}");
}

#[test]
fn the_driver_stops_for_good_when_the_arm_stops_answering() {
    // The emulator killed mid-stream; the driver must notice (no joint
    // feedback for its 200 ms feedback watchdog), quick-stop, and refuse every later target.
    let name = bus_name("killed");
    let emu = Emulator::start(&name, &[]);
    let mut sniffer = VirtualBus::open(&name).unwrap();
    let driver = start_driver(&name);
    let goal = [0.1, 0.4, -0.4, 0.0, 0.0, 0.0];
    for _ in 0..40 {
        driver.set_target(goal, 0.02).unwrap();
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(!driver.state().feedback_lost);
    drain(&mut sniffer);
    let killed = Instant::now();
    drop(emu); // SIGKILL
    let mut refused = None;
    while killed.elapsed() < Duration::from_secs(2) {
        if let Err(e) = driver.set_target(goal, 0.02) {
            refused = Some((e, killed.elapsed()));
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let (e, after) = refused.expect("targets were still taken 2 s after the arm went silent");
    assert!(matches!(e, DriverError::FeedbackLost { ms: 200 }), "{e}");
    assert!(after >= Duration::from_millis(190), "the fault came before its 200 ms: {after:?}");
    eprintln!("feedback lost noticed {} ms after the arm went silent", after.as_millis());
    let s = driver.state();
    assert!(s.feedback_lost && s.quick_stopped && s.health.feedback_losses == 1, "{s:?}");
    assert!(wait_for(&mut sniffer, Duration::from_millis(100), quick_stop).is_some());
    // Nothing moves the arm after the fault: no target frame in the next 300 ms.
    let target = wait_for(&mut sniffer, Duration::from_millis(300), |m| {
        matches!(m, Message::JointTarget { .. })
    });
    assert!(target.is_none(), "a joint target was sent after the arm went silent");
    driver.shutdown();
}

#[test]
fn cli_run_whose_arm_pauses_stops_motion_and_fails_and_reports_an_unreached_target() {
    let name = bus_name("paused");
    let bus = format!("virtual:{name}");
    let dir = std::env::temp_dir().join(format!("bas-piper-paused-{}", std::process::id()));
    let emu = Emulator::start(&name, &[]);
    // 6 chunks x 10 rows at 10 Hz: 6 s of slow motion of joint 1.
    let chunks: Vec<Vec<[f64; 7]>> = (0..6)
        .map(|k| {
            (0..10)
                .map(|t| [0.005 * (k * 10 + t) as f64, 0.3, -0.3, 0.0, 0.0, 0.0, 0.035])
                .collect()
        })
        .collect();
    let file = write_chunks(&dir, &chunks);
    let mut sniffer = VirtualBus::open(&name).unwrap();
    let run = Command::new(env!("CARGO_BIN_EXE_bas"))
        .args(["piper", "run", "--bus", &bus, "--chunks", file.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The arm (the emulator process) freezes for 1 s once the run is under way.
    assert!(
        wait_for(&mut sniffer, Duration::from_secs(10), |m| matches!(
            m,
            Message::JointTarget { .. }
        ))
        .is_some()
    );
    std::thread::sleep(Duration::from_millis(1000));
    drain(&mut sniffer);
    signal(&emu, "STOP");
    let paused = Instant::now();
    let stop_at =
        wait_for(&mut sniffer, Duration::from_secs(2), quick_stop).expect("no quick stop");
    let after = stop_at.saturating_duration_since(paused);
    eprintln!("quick stop {} ms after the arm froze (feedback watchdog 200 ms)", after.as_millis());
    assert!(
        after >= Duration::from_millis(150) && after < Duration::from_millis(1000),
        "{after:?}"
    );
    // No motion after the fault, while frozen and after the arm answers again.
    let moved = |sniffer: &mut VirtualBus| {
        wait_for(sniffer, Duration::from_millis(400), |m| matches!(m, Message::JointTarget { .. }))
    };
    assert!(moved(&mut sniffer).is_none(), "motion sent while the arm was silent");
    std::thread::sleep(Duration::from_millis(1000).saturating_sub(paused.elapsed()));
    signal(&emu, "CONT");
    assert!(moved(&mut sniffer).is_none(), "motion resumed after the fault");
    let out = run.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("the arm stopped answering after"), "{err}");
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).expect("the run's summary");
    assert_eq!(r["feedback_lost"], true, "{r}");
    assert_eq!(r["feedback_watchdog_ms"], 200, "{r}");
    assert!(r["commands"].as_u64().unwrap() < 60, "{r}");

    // A first row far from the arm is ramped under --max-joint-speed, never jumped to; a target
    // the arm cannot reach in the settle time is reported (rc 0: reported, not a fault).
    let far = vec![vec![[0.8, 0.3, -0.3, 0.0, 0.0, 0.0, 0.035]; 3]];
    let file = dir.join("far.json");
    std::fs::write(&file, serde_json::to_string(&far).unwrap()).unwrap();
    let mut sniffer = VirtualBus::open(&name).unwrap();
    let codec = Codec::default();
    let run = std::thread::spawn({
        let (bus, file) = (bus.clone(), file.clone());
        move || {
            bas(&[
                "piper",
                "run",
                "--bus",
                &bus,
                "--chunks",
                file.to_str().unwrap(),
                "--max-joint-speed",
                "0.1",
            ])
        }
    });
    let mut joint1 = Vec::new();
    let t0 = Instant::now();
    while !run.is_finished() && t0.elapsed() < Duration::from_secs(20) {
        if let Ok(Some(r)) = sniffer.recv_timeout(Duration::from_millis(5))
            && let Ok(Message::JointTarget { pair: 0, a, .. }) = codec.decode(&r.frame)
        {
            joint1.push(a);
        }
    }
    let out = run.join().unwrap();
    let r = json_of(&out);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(r["target_reached"], false, "{r}");
    let e = r["final_error_rad"].as_f64().unwrap();
    assert!((0.5..0.8).contains(&e), "0.1 rad/s for ~1.3 s leaves most of 0.8 rad: {r}");
    assert!(
        // The first run left joint 1 below 0.07 rad.
        joint1.len() > 50 && joint1[0] < 0.07,
        "the first command is next to where the arm is, not at 0.8 rad: {:?}",
        &joint1[..3.min(joint1.len())]
    );
    // 0.1 rad/s at 200 Hz: at most 0.5 mrad per command (the codec's 0.001-degree steps aside).
    let step = joint1.windows(2).map(|w| (w[1] - w[0]).abs()).fold(0.0, f64::max);
    assert!(step < 0.0005 + 1e-4, "largest step {step} rad");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Streams `goal` for `d`, one target every 5 ms, while the driver takes them.
fn stream_for(driver: &Driver, goal: [f64; 6], d: Duration) -> Result<(), DriverError> {
    let t0 = Instant::now();
    while t0.elapsed() < d {
        driver.set_target(goal, 0.02)?;
        std::thread::sleep(Duration::from_millis(5));
    }
    Ok(())
}

#[test]
fn frames_lost_on_the_bus_stop_motion_within_the_feedback_watchdog_and_only_then() {
    // Fault injection on the driver's receive side (LossyBus over the virtual bus, the emulator
    // in its own process). The property: motion stops within the stated 200 ms feedback watchdog
    // (plus 100 ms of scheduling slack for a loaded 2-core test machine; ~205 ms when idle) of
    // the arm's feedback going missing, and a
    // loss that leaves every joint pair fresh does not stop it.
    use bas_piper::bus::{LossyBus, RxLoss};
    use std::sync::Arc;
    use std::sync::atomic::Ordering::Relaxed;
    let name = bus_name("lossy");
    let _emu = Emulator::start(&name, &[]);
    let mut sniffer = VirtualBus::open(&name).unwrap();
    let start = |loss: &Arc<RxLoss>| {
        let bus = LossyBus::new(Box::new(VirtualBus::open(&name).unwrap()), loss.clone(), 7);
        Driver::start(Box::new(bus), DriverConfig::default()).expect("start-up")
    };
    let goal = [0.2, 0.5, -0.4, 0.1, 0.0, 0.2];

    // Half of all frames lost at random, and 100 ms of silence (half the watchdog: slack for a
    // loaded machine): the arm is still driven to its target.
    let loss = Arc::new(RxLoss::default());
    let driver = start(&loss);
    loss.per_mille.store(500, Relaxed);
    stream_for(&driver, goal, Duration::from_millis(600))
        .expect("half the frames lost is no fault");
    loss.all.store(true, Relaxed);
    stream_for(&driver, goal, Duration::from_millis(100)).expect("100 ms of silence is no fault");
    loss.all.store(false, Relaxed);
    stream_for(&driver, goal, Duration::from_millis(400)).expect("feedback came back");
    let s = driver.state();
    assert!(!s.feedback_lost && s.health.feedback_losses == 0, "{s:?}");
    assert!(loss.lost.load(Relaxed) > 100, "{} frames lost", loss.lost.load(Relaxed));
    for j in 0..6 {
        assert!((s.joints_rad[j] - goal[j]).abs() < 2e-2, "joint {}: {:?}", j + 1, s.joints_rad);
    }
    driver.shutdown();

    // Losing every frame of one joint pair (joints 3 and 4, id 0x2A6) is losing the feedback:
    // the other frames still arrive, the fault comes all the same.
    let pair: fn(&RxLoss) = |l| l.id.store(0x2A6, Relaxed);
    let all: fn(&RxLoss) = |l| l.all.store(true, Relaxed);
    for (what, lose) in [("one joint pair's frames", pair), ("every frame", all)] {
        let loss = Arc::new(RxLoss::default());
        let driver = start(&loss);
        stream_for(&driver, goal, Duration::from_millis(200)).unwrap();
        drain(&mut sniffer);
        let lost_at = Instant::now();
        lose(&loss);
        let e = stream_for(&driver, goal, Duration::from_secs(2))
            .expect_err("targets were taken 2 s after the feedback went");
        assert!(matches!(e, DriverError::FeedbackLost { ms: 200 }), "{what}: {e}");
        let stop_at = wait_for(&mut sniffer, Duration::from_millis(500), quick_stop)
            .unwrap_or_else(|| panic!("{what}: no quick stop"));
        let after = stop_at.saturating_duration_since(lost_at);
        eprintln!(
            "{what} lost: quick stop after {} ms (feedback watchdog 200 ms)",
            after.as_millis()
        );
        assert!(
            after >= Duration::from_millis(190) && after <= Duration::from_millis(300),
            "{what}: quick stop {after:?} after the loss began"
        );
        let moved = wait_for(&mut sniffer, Duration::from_millis(300), |m| {
            matches!(m, Message::JointTarget { .. })
        });
        assert!(moved.is_none(), "{what}: a joint target was sent after the fault");
        driver.shutdown();
    }
}
