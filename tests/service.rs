//! The real `bas serve` binary over real iceoryx2 shared memory: correctness against the
//! in-process calibrator, many client processes at once, the client limit, malformed requests,
//! killed clients, server restarts, a second server, SIGHUP reload and SIGTERM shutdown.

use bas_core::ActionChunk;
use bas_core::checkpoint::Checkpoint;
use bas_gate::{
    Calibrate, Calibrator, GateConfig, Instruction, Mode, Probe, ProbeMask, ProbeView, Request,
};
use bas_service::wire::{self, RequestHeader, kind, section, status};
use bas_service::{Client, ClientOptions, ProbeMaskArg, ServiceError};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

const INSTRUCTION: &str = "pick up the milk and place it in the basket";

fn service(name: &str) -> String {
    format!("bastest/{}/{name}", std::process::id())
}

/// A running `bas serve`; killed on drop.
struct Serve {
    child: Child,
    lines: mpsc::Receiver<String>,
}

impl Serve {
    fn start(service: &str, extra: &[&str]) -> Serve {
        let mut child = Command::new(env!("CARGO_BIN_EXE_bas"))
            .args(["serve", "--service", service])
            .args(extra)
            .env("RUST_LOG", "info")
            .stderr(Stdio::piped())
            .spawn()
            .expect("start bas serve");
        let (tx, lines) = mpsc::channel();
        let stderr = child.stderr.take().unwrap();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        let s = Serve { child, lines };
        s.wait_for("serving", Duration::from_secs(20));
        s
    }

    /// Waits for a log line containing `needle`; panics with the log so far otherwise.
    fn wait_for(&self, needle: &str, timeout: Duration) -> Vec<String> {
        let deadline = Instant::now() + timeout;
        let mut seen = Vec::new();
        while Instant::now() < deadline {
            if let Ok(l) = self.lines.recv_timeout(Duration::from_millis(50)) {
                let hit = l.contains(needle);
                seen.push(l);
                if hit {
                    return seen;
                }
            }
        }
        panic!("no `{needle}` from bas serve within {timeout:?}; log:\n{}", seen.join("\n"));
    }

    fn signal(&self, sig: &str) {
        assert!(
            Command::new("kill")
                .args([sig, &self.child.id().to_string()])
                .status()
                .unwrap()
                .success()
        );
    }
}

impl Drop for Serve {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn client(service: &str) -> Client {
    Client::connect(
        service,
        ClientOptions { timeout: Duration::from_secs(5), ..ClientOptions::default() },
    )
    .expect("connect")
}

fn default_checkpoint_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/default-checkpoint")
}

fn inproc() -> Calibrator {
    Calibrator::new(
        Checkpoint::load(&default_checkpoint_dir()).unwrap(),
        None,
        GateConfig::default(),
    )
    .unwrap()
}

fn chunk(seed: u64) -> Vec<f32> {
    (0..70).map(|i| (((i as u64 + 1) * (seed + 3)) as f32 * 0.137).sin() * 0.8).collect()
}

/// A 10 x 7 chunk of `values`.
fn ac(values: &[f32]) -> ActionChunk {
    ActionChunk::new(10, 7, values.to_vec()).unwrap()
}

fn expected(cal: &Calibrator, base: &[f32], mode: Mode) -> Vec<f32> {
    let b = ActionChunk::new(10, 7, base.to_vec()).unwrap();
    cal.calibrate(&Request { mode, ..Request::core(&b, INSTRUCTION) }).unwrap().action.into_vec()
}

#[test]
fn served_results_equal_the_in_process_calibrator() {
    let name = service("equal");
    let _s = Serve::start(&name, &[]);
    let mut c = client(&name);
    let cal = inproc();
    for (seed, mode) in [(1, Mode::Core), (2, Mode::Frozen), (3, Mode::Random), (4, Mode::Core)] {
        let base = chunk(seed);
        let r = c.calibrate(&Request { mode, ..Request::core(&ac(&base), INSTRUCTION) }).unwrap();
        assert_eq!(r.action, expected(&cal, &base, mode), "{mode}");
        assert_eq!(r.trace.mode, wire::mode_code(mode));
    }
    // The episode seed crosses the wire: the served random control draws what the in-process
    // one draws for that episode, and another episode draws otherwise.
    let base = chunk(5);
    let b = ActionChunk::new(10, 7, base.clone()).unwrap();
    let mut served = |seed| {
        let req =
            Request { mode: Mode::Random, episode_seed: seed, ..Request::core(&b, INSTRUCTION) };
        c.calibrate(&req).unwrap().action
    };
    let local = |seed| {
        let req =
            Request { mode: Mode::Random, episode_seed: seed, ..Request::core(&b, INSTRUCTION) };
        cal.calibrate(&req).unwrap().action.into_vec()
    };
    assert_eq!(served(7_000_001), local(7_000_001));
    assert_ne!(served(7_000_001), served(7_000_002));
    // Probe: same bytes as the in-process probe; pres mode uses the gate.
    let (w, h) = (224usize, 224usize);
    let image: Vec<u8> = (0..w * h * 3).map(|i| (i * 31 % 253) as u8).collect();
    let mask: Vec<u8> = (0..w * h).map(|i| u8::from(i % 7 == 0)).collect();
    let view = c.probe(&image, w, h, ProbeMaskArg::Binary(&mask), false).unwrap();
    assert_eq!(view, Probe::default().apply(&image, w, h, ProbeMask::Binary(&mask)).unwrap());
    let ids: Vec<u32> = (0..(w * h) as u32).map(|i| i % 5).collect();
    let by_ids = c.probe(&image, w, h, ProbeMaskArg::Ids { ids: &ids, keep: &[2] }, true).unwrap();
    assert_eq!(
        by_ids,
        Probe::new(bas_gate::BackgroundAttenuation::reference())
            .apply(&image, w, h, ProbeMask::Ids { ids: &ids, keep: &[2] })
            .unwrap()
    );
    let base = chunk(5);
    let probe_action: Vec<f32> = base.iter().map(|v| v + 0.05).collect();
    let (mid, pmid, late) = (vec![0.0f32; 32], vec![0.1f32; 32], vec![0.3f32; 32]);
    let r = c
        .calibrate(&Request {
            mode: Mode::Pres,
            probe_action: Some(ac(&probe_action).view()),
            visual: Some(bas_gate::VisualFeatures {
                mid: &mid,
                late: &late,
                probe_mid: &pmid,
                probe_late: &late,
            }),
            ..Request::core(&ac(&base), INSTRUCTION)
        })
        .unwrap();
    assert_eq!(r.trace.probe_used, 1);
    assert!(r.trace.tau > 0.0 && r.trace.fusion_weight > 0.0);
    let info = c.info().unwrap();
    assert_eq!(info["protocol_version"], 2);
    // Zero-copy: every f32 section of these requests was read in place from shared memory.
    assert_eq!(info["sections_copied"], 0);
    assert_eq!(info["checkpoint"]["source"], "embedded default");
    assert_eq!(info["checkpoint"]["encoder"], "bow");
    assert_eq!(info["checkpoint"]["action_space"], "libero_env");
    assert!(info["latency"]["p50_us"].as_f64().unwrap() > 0.0);
    assert_eq!(info["modes"].as_array().unwrap().len(), bas_gate::calibrator::MODES.len());
}

/// A blocked server is woken by its doorbell, not found by its poll interval: with `--wait event`
/// and `--poll-ms 60000`, every request after an idle pause is answered (the client gives up
/// after 5 s); also by the next server after a clean stop (the client opens the new bell) and
/// after a kill (the next server reuses the bell).
#[test]
fn a_sleeping_server_is_woken_by_its_doorbell_across_restarts() {
    let name = service("doorbell");
    let args = ["--wait", "event", "--poll-ms", "60000"];
    let mut s = Serve::start(&name, &args);
    let mut c = client(&name);
    let base = ac(&chunk(2));
    let ask = |c: &mut Client| {
        for _ in 0..3 {
            std::thread::sleep(Duration::from_millis(30));
            let t = Instant::now();
            c.calibrate(&Request::core(&base, INSTRUCTION)).expect("answered");
            assert!(t.elapsed() < Duration::from_secs(3), "took {:?}", t.elapsed());
        }
    };
    for stop in ["-TERM", "-KILL"] {
        ask(&mut c);
        let _ = Command::new("kill").args([stop, &s.child.id().to_string()]).status();
        let _ = s.child.wait();
        s = Serve::start(&name, &args);
    }
    ask(&mut c);
}

#[test]
fn the_cadence_waits_answer_a_robot_rate_client_bursts_and_a_client_back_from_a_pause() {
    for wait in ["cadence", "warm"] {
        cadence_wait_answers(wait);
    }
}

fn cadence_wait_answers(wait: &str) {
    let name = service(wait);
    let _s = Serve::start(&name, &["--wait", wait]);
    let mut c = client(&name);
    let served = |c: &mut Client| c.info().unwrap()["requests_served"].as_u64().unwrap();
    let before = served(&mut c);
    let cal = inproc();
    let mut seed = 0;
    let mut call = |c: &mut Client| {
        seed += 1;
        let base = chunk(seed);
        let r = c.calibrate(&Request::core(&ac(&base), INSTRUCTION)).unwrap();
        assert_eq!(r.action, expected(&cal, &base, Mode::Core), "chunk {seed}");
    };
    // 10 ms apart (learnt as a cadence), with a second request right behind every fifth.
    for k in 0..30 {
        std::thread::sleep(Duration::from_millis(10));
        call(&mut c);
        if k % 5 == 0 {
            call(&mut c);
        }
    }
    // Off its cadence: early, then after a pause far longer than the period.
    std::thread::sleep(Duration::from_millis(3));
    call(&mut c);
    std::thread::sleep(Duration::from_millis(400));
    let t = Instant::now();
    call(&mut c);
    assert!(t.elapsed() < Duration::from_secs(1), "answered after the pause: {:?}", t.elapsed());
    // Every chunk was sent once: the client never took an answered request for a dropped one
    // (it did, for a third of the chunks at a 50 ms cadence on a slow VM, and sent them again).
    assert_eq!(served(&mut c), before + 1 + seed, "{seed} chunks");
    // Both warm the forward before a chunk that is due (the model learnt the 10 ms period).
    let warmups = c.info().unwrap()["warmups"].as_u64().unwrap();
    assert!(warmups >= 5, "--wait {wait}: {warmups} warm-ups in 30 periods");
}

/// Re-run by `many_client_processes_get_exactly_their_own_responses` as a client process.
#[test]
fn client_worker() {
    let Ok(name) = std::env::var("BAS_TEST_WORKER_SERVICE") else { return };
    let id: u64 = std::env::var("BAS_TEST_WORKER_ID").unwrap().parse().unwrap();
    let requests: u64 =
        std::env::var("BAS_TEST_WORKER_REQUESTS").map_or(200, |v| v.parse().unwrap());
    let cal = inproc();
    let mut c = client(&name);
    for k in 0..requests {
        let base = chunk(id * 1000 + k);
        let r = c
            .calibrate(&Request {
                chunk_index: k,
                episode_seed: 0,
                ..Request::core(&ac(&base), INSTRUCTION)
            })
            .unwrap();
        assert_eq!(r.action, expected(&cal, &base, Mode::Core), "worker {id}, request {k}");
    }
}

fn worker(name: &str, id: u64, requests: u64) -> Child {
    Command::new(std::env::current_exe().unwrap())
        .env("BAS_TEST_WORKER_REQUESTS", requests.to_string())
        .args(["--exact", "client_worker", "--nocapture", "--test-threads", "1"])
        .env("BAS_TEST_WORKER_SERVICE", name)
        .env("BAS_TEST_WORKER_ID", id.to_string())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

#[test]
fn many_client_processes_get_exactly_their_own_responses() {
    let name = service("many");
    let _s = Serve::start(&name, &["--max-clients", "8"]);
    let workers: Vec<Child> = (1..=4).map(|id| worker(&name, id, 200)).collect();
    for (i, w) in workers.into_iter().enumerate() {
        let out = w.wait_with_output().unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success() && text.contains("1 passed"),
            "worker {}:\n{text}\n{}",
            i + 1,
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

#[test]
fn clients_beyond_the_maximum_are_refused_clearly() {
    let name = service("limit");
    let _s = Serve::start(&name, &["--max-clients", "2"]);
    let a = client(&name);
    let b = client(&name);
    let e = Client::connect(&name, ClientOptions::default())
        .err()
        .expect("third client must be refused");
    assert!(
        matches!(e, ServiceError::Limit(_)) && e.to_string().contains("maximum number of clients"),
        "{e}"
    );
    drop((a, b));
    // A freed slot can be taken again.
    let mut c = client(&name);
    assert!(c.info().is_ok());
}

#[test]
fn malformed_requests_get_error_responses_and_the_server_keeps_serving() {
    let name = service("malformed");
    let _s = Serve::start(&name, &["--max-request-bytes", "4096"]);
    let mut c = client(&name);
    let base = chunk(9);
    let mut good = Vec::new();
    wire::put_f32s(&mut good, &base);
    let text = INSTRUCTION.as_bytes();
    let header = |f: &dyn Fn(&mut RequestHeader)| {
        let mut h = RequestHeader {
            kind: kind::CALIBRATE,
            mode: 1,
            rows: 10,
            cols: 7,
            ..Default::default()
        };
        h.sections[section::BASE] = 280;
        h.sections[section::INSTRUCTION] = text.len() as u32;
        f(&mut h);
        h
    };
    let payload = |base: &[u8]| [base, text].concat();
    let mut nan = good.clone();
    nan[8..12].copy_from_slice(&f32::NAN.to_le_bytes());
    let cases: Vec<(&str, RequestHeader, Vec<u8>, u16, &str)> = vec![
        ("version", header(&|h| h.version = 7), payload(&good), status::BAD_VERSION, "version 7"),
        ("magic", header(&|h| h.magic = 0xdead_beef), payload(&good), status::BAD_VERSION, "magic"),
        ("kind", header(&|h| h.kind = 42), payload(&good), status::BAD_KIND, "kind 42"),
        ("dims", header(&|h| h.cols = 6), payload(&good), status::BAD_REQUEST, "10 x 6"),
        ("nan", header(&|_| {}), payload(&nan), status::BAD_REQUEST, "NaN"),
        ("mode", header(&|h| h.mode = 9), payload(&good), status::BAD_REQUEST, "mode code 9"),
        (
            "truncated",
            header(&|_| {}),
            payload(&good)[..200].to_vec(),
            status::TRUNCATED,
            "payload has 200",
        ),
        (
            "oversized",
            header(&|h| h.sections[section::FEATURES] = 8192),
            [payload(&good), vec![0u8; 8192]].concat(),
            status::TOO_LARGE,
            "a payload of 8,515 bytes exceeds the server's maximum of 4 KiB",
        ),
        (
            "utf8",
            header(&|h| h.sections[section::INSTRUCTION] = 2),
            [good.clone(), vec![0xff, 0xfe]].concat(),
            status::BAD_REQUEST,
            "UTF-8",
        ),
        (
            "pres without probe",
            header(&|h| h.mode = 3),
            payload(&good),
            status::BAD_REQUEST,
            "probe_action",
        ),
    ];
    for (what, h, p, want, msg) in cases {
        let r = c.request(h, &p).unwrap();
        let m = String::from_utf8_lossy(&r.payload);
        assert_eq!(r.header.status, want, "{what}: {m}");
        assert!(m.contains(msg), "{what}: `{m}` should mention `{msg}`");
        // And the next proper request is served.
        let ok = c.calibrate(&Request::core(&ac(&base), INSTRUCTION)).unwrap();
        assert_eq!(ok.action.len(), 70, "{what}");
    }
    let info = c.info().unwrap();
    assert!(info["requests_refused"].as_u64().unwrap() >= 10);
    assert_eq!(info["requests_panicked"].as_u64(), Some(0), "{info}");
}

#[test]
fn a_probe_whose_byte_count_wraps_is_refused_and_the_server_keeps_serving() {
    // Cols x rows fits in 64 bits, x 3 wraps to 26, the image's length. This
    // request used to pass the size check and abort the server allocating 8 GB.
    let name = service("probewrap");
    let _s = Serve::start(&name, &[]);
    let mut c = client(&name);
    let mut h = RequestHeader {
        kind: kind::PROBE,
        rows: 3_062_868_337,
        cols: 2_007_567_422,
        ..Default::default()
    };
    h.sections[section::IMAGE] = 26;
    let r = c.request(h, &[9u8; 26]).unwrap();
    let m = String::from_utf8_lossy(&r.payload);
    assert_eq!(r.header.status, status::BAD_REQUEST, "{m}");
    assert!(m.contains("too many pixels"), "{m}");
    let img = vec![100u8; 4 * 4 * 3];
    assert_eq!(c.probe(&img, 4, 4, ProbeMaskArg::None, false).unwrap().len(), 48);
    let base = chunk(2);
    assert_eq!(
        c.calibrate(&Request::core(&ac(&base), INSTRUCTION)).unwrap().action,
        expected(&inproc(), &base, Mode::Core)
    );
}

#[test]
fn a_request_that_computes_longer_than_the_old_resend_interval_is_answered_once() {
    // The client used to resend with a new id after 250 ms and abandon the
    // original, so a request that takes longer to compute (here a 4000 x 4000 probe, ~1 s) could
    // never succeed while the server computed every abandoned copy in turn.
    let name = service("slow");
    let _s = Serve::start(&name, &["--max-request-bytes", "67108864"]);
    let mut c = Client::connect(
        &name,
        ClientOptions { timeout: Duration::from_secs(30), ..ClientOptions::default() },
    )
    .unwrap();
    let served = |c: &mut Client| c.info().unwrap()["requests_served"].as_u64().unwrap();
    let before = served(&mut c);
    let (w, h) = (4000, 4000);
    let img: Vec<u8> = (0..w * h * 3).map(|i| ((i * 7919) % 251) as u8).collect();
    let t = Instant::now();
    let out = c.probe(&img, w, h, ProbeMaskArg::None, false).unwrap();
    let took = t.elapsed();
    eprintln!("a {w} x {h} probe through the service took {took:?}");
    assert_eq!(out, Probe::default().apply(&img, w, h, ProbeMask::None).unwrap());
    // The first info, then the probe once: nothing was sent twice.
    assert_eq!(served(&mut c), before + 2);
}

#[test]
fn requests_a_timed_out_client_abandoned_are_not_computed() {
    let name = service("abandon");
    let s = Serve::start(&name, &[]);
    let mut quick = Client::connect(
        &name,
        ClientOptions { timeout: Duration::from_millis(300), ..ClientOptions::default() },
    )
    .unwrap();
    s.signal("-STOP");
    let base = chunk(6);
    let e = quick.calibrate(&Request::core(&ac(&base), INSTRUCTION)).unwrap_err();
    assert!(matches!(e, ServiceError::Timeout { .. }), "{e}");
    // `quick` stays connected: its request waits in the server's queue, its answer unwanted.
    s.signal("-CONT");
    let mut c = client(&name);
    let info = c.info().unwrap();
    // iceoryx2 drops a request whose client stopped waiting when the server takes it; one taken
    // just as its client gave up is computed once (seen 1 in 6 runs on a loaded machine), never
    // more: nothing resends it.
    assert!(info["requests_served"].as_u64().unwrap() <= 1, "{info}");
    let base = chunk(7);
    assert_eq!(
        c.calibrate(&Request::core(&ac(&base), INSTRUCTION)).unwrap().action,
        expected(&inproc(), &base, Mode::Core)
    );
    drop(quick);
}

#[test]
fn a_client_killed_mid_request_does_not_wedge_the_server() {
    let name = service("killed");
    let _s = Serve::start(&name, &["--max-clients", "2"]);
    for _ in 0..3 {
        // A worker that never stops sending, killed at some point in the middle of its stream.
        let mut w = worker(&name, 7, u64::MAX);
        std::thread::sleep(Duration::from_millis(300));
        let _ = w.kill();
        let _ = w.wait();
    }
    // Both client slots are usable again and requests are answered.
    let mut a = client(&name);
    let mut b = client(&name);
    let base = chunk(3);
    assert_eq!(
        a.calibrate(&Request::core(&ac(&base), INSTRUCTION)).unwrap().action,
        expected(&inproc(), &base, Mode::Core)
    );
    assert!(b.info().is_ok());
}

#[test]
fn clients_reconnect_within_a_second_after_a_server_restart() {
    let name = service("restart");
    let first = Serve::start(&name, &[]);
    let mut c = client(&name);
    let base = chunk(4);
    let want = expected(&inproc(), &base, Mode::Core);
    assert_eq!(c.calibrate(&Request::core(&ac(&base), INSTRUCTION)).unwrap().action, want);
    first.signal("-KILL");
    drop(first);
    let _second = Serve::start(&name, &[]);
    let t = Instant::now();
    let r = c.calibrate(&Request::core(&ac(&base), INSTRUCTION)).unwrap();
    let took = t.elapsed();
    eprintln!("reconnected after the restart in {took:?}");
    assert_eq!(r.action, want);
    assert!(took < Duration::from_secs(1), "reconnection took {took:?}");
}

#[test]
fn a_restarted_server_with_other_limits_is_refused_while_clients_hold_the_old_ones() {
    // iceoryx2 keeps a service its clients hold open, with the limits it was
    // created with; a new server must not report one --max-clients and enforce another.
    let name = service("limits");
    let first = Serve::start(&name, &["--max-clients", "4"]);
    let mut c = client(&name);
    let base = chunk(5);
    let want = expected(&inproc(), &base, Mode::Core);
    assert_eq!(c.calibrate(&Request::core(&ac(&base), INSTRUCTION)).unwrap().action, want);
    first.signal("-KILL");
    drop(first);
    for other in ["8", "2"] {
        let out = Command::new(env!("CARGO_BIN_EXE_bas"))
            .args(["serve", "--service", &name, "--max-clients", other])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "--max-clients {other} was served: {err}");
        assert!(
            err.contains(&format!("is still open with max_clients 4 (1 client(s) of the previous server still connected), so --max-clients {other} cannot be enforced: serve it with --max-clients 4")),
            "{err}"
        );
    }
    // The same limits serve, and the connected client goes on.
    let _second = Serve::start(&name, &["--max-clients", "4"]);
    assert_eq!(c.calibrate(&Request::core(&ac(&base), INSTRUCTION)).unwrap().action, want);
    assert_eq!(c.info().unwrap()["max_clients"], 4);
    // Once every client is gone the service goes with the server, and any limit serves.
    drop(c);
    drop(_second);
    let _third = Serve::start(&name, &["--max-clients", "8"]);
    assert_eq!(client(&name).info().unwrap()["max_clients"], 8);
}

#[test]
fn a_second_server_on_the_same_service_is_refused() {
    let name = service("second");
    let _s = Serve::start(&name, &[]);
    let out = Command::new(env!("CARGO_BIN_EXE_bas"))
        .args(["serve", "--service", &name])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("already being served by another `bas serve`"), "{err}");
}

#[test]
fn sighup_reloads_the_checkpoint_without_dropping_requests_and_sigterm_stops() {
    let dir = std::env::temp_dir().join(format!("bas-reload-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    for f in ["calibrator.json", "calibrator.safetensors"] {
        std::fs::copy(default_checkpoint_dir().join(f), dir.join(f)).unwrap();
    }
    let name = service("reload");
    let s = Serve::start(&name, &["--checkpoint", dir.to_str().unwrap()]);
    let mut c = client(&name);
    let id0 = c.info().unwrap()["checkpoint"]["id"].clone();
    let base = chunk(6);
    let before = c.calibrate(&Request::core(&ac(&base), INSTRUCTION)).unwrap().action;

    // A different checkpoint (other records, few epochs) replaces the files in place.
    let records = dir.join("records.json");
    let bas = env!("CARGO_BIN_EXE_bas");
    assert!(
        Command::new(bas)
            .args([
                "records",
                "synth",
                "--out",
                records.to_str().unwrap(),
                "--states",
                "80",
                "--shape",
                "pi05",
                "--seed",
                "3"
            ])
            .status()
            .unwrap()
            .success()
    );
    let other = dir.join("other");
    assert!(
        Command::new(bas)
            .args([
                "train",
                "--records",
                records.to_str().unwrap(),
                "--out",
                other.to_str().unwrap(),
                "--action-dim",
                "7",
                "--epochs",
                "3",
                "--quiet"
            ])
            .status()
            .unwrap()
            .success()
    );
    for f in ["calibrator.json", "calibrator.safetensors"] {
        std::fs::copy(other.join(f), dir.join(format!("{f}.new"))).unwrap();
        std::fs::rename(dir.join(format!("{f}.new")), dir.join(f)).unwrap();
    }
    s.signal("-HUP");
    // Requests keep being answered while the reload runs; then the new checkpoint answers.
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut changed = false;
    while Instant::now() < deadline {
        let now = c
            .calibrate(&Request::core(&ac(&base), INSTRUCTION))
            .expect("no request may fail during a reload")
            .action;
        if now != before {
            changed = true;
            break;
        }
    }
    assert!(changed, "the reloaded checkpoint never answered");
    assert_ne!(c.info().unwrap()["checkpoint"]["id"], id0);
    s.wait_for("checkpoint reloaded", Duration::from_secs(5));
    assert_eq!(c.info().unwrap()["last_reload"]["ok"], true);

    // A reload that fails (a corrupt file) keeps the previous checkpoint and says so in `info`,
    // not only in the log.
    let id1 = c.info().unwrap()["checkpoint"]["id"].clone();
    let after = c.calibrate(&Request::core(&ac(&base), INSTRUCTION)).unwrap().action;
    std::fs::write(dir.join("calibrator.json"), "{ not json").unwrap();
    s.signal("-HUP");
    s.wait_for("reload failed", Duration::from_secs(5));
    let info = c.info().unwrap();
    assert_eq!(info["last_reload"]["ok"], false, "{info}");
    assert!(info["last_reload"]["error"].as_str().unwrap().contains("calibrator.json"), "{info}");
    assert_eq!(info["checkpoint"]["id"], id1);
    assert_eq!(c.calibrate(&Request::core(&ac(&base), INSTRUCTION)).unwrap().action, after);

    s.signal("-TERM");
    s.wait_for("stopped", Duration::from_secs(5));
    let mut s = s;
    let code = s.child.wait().unwrap();
    assert!(code.success(), "{code:?}");
}

#[test]
fn the_client_and_the_in_process_calibrator_are_the_same_calibrate() {
    // One interface: whatever calibrates takes a `dyn Calibrate`. Carrier-supplied features go
    // over the wire too (the evaluation's old service backend dropped them).
    let name = service("trait");
    let _s = Serve::start(&name, &[]);
    let mut remote: Box<dyn Calibrate> = Box::new(client(&name));
    let mut local: Box<dyn Calibrate> = Box::new(inproc());
    let base = ActionChunk::new(10, 7, chunk(8)).unwrap();
    let features: Vec<f32> = (0..25).map(|i| (i as f32 * 0.37).sin()).collect();
    for instruction in [Instruction::Text(INSTRUCTION), Instruction::Features(&features)] {
        let req = Request {
            instruction: Some(instruction),
            step: 3,
            chunk_index: 1,
            episode_seed: 0,
            ..Request::core(&base, INSTRUCTION)
        };
        let (r, l) = (remote.calibrate(&req).unwrap(), local.calibrate(&req).unwrap());
        assert_eq!(r.action, l.action, "{instruction:?}");
        assert_eq!(
            (r.trace.mode, r.trace.step, r.trace.chunk_index, r.trace.probe_used),
            (l.trace.mode, 3, 1, false)
        );
        assert_eq!(
            (r.trace.residual_norm, r.trace.residual_scale, r.trace.tau),
            (l.trace.residual_norm, l.trace.residual_scale, l.trace.tau)
        );
    }
    let text = remote.calibrate(&Request::core(&base, INSTRUCTION)).unwrap().action;
    let feat = remote
        .calibrate(&Request {
            instruction: Some(Instruction::Features(&features)),
            ..Request::core(&base, INSTRUCTION)
        })
        .unwrap()
        .action;
    assert_ne!(text, feat, "the features were used, not dropped");
    let img: Vec<u8> = (0..16 * 12 * 3).map(|i| (i * 37 % 256) as u8).collect();
    let keep: Vec<u8> = (0..16 * 12).map(|i| u8::from(i % 3 == 0)).collect();
    for view in [ProbeView::Canonical, ProbeView::Reference] {
        let mask = ProbeMask::Binary(&keep);
        assert_eq!(
            remote.probe(&img, 16, 12, mask, view).unwrap(),
            local.probe(&img, 16, 12, mask, view).unwrap(),
            "{view:?}"
        );
    }
    let e = remote
        .calibrate(&Request {
            instruction: Some(Instruction::Features(&features[..3])),
            ..Request::core(&base, INSTRUCTION)
        })
        .unwrap_err();
    assert!(e.to_string().contains("25"), "{e}");
}

#[test]
fn an_instruction_with_no_known_word_is_flagged_in_the_trace() {
    // "xyzzy" or another script under bow are calibrated with all-zero
    // features; the trace now says so, in process and over the service. Whitespace alone is no
    // instruction: refused by name, over the service and in process.
    let name = service("unknown");
    let _s = Serve::start(&name, &[]);
    let mut c = client(&name);
    let base = chunk(3);
    let local = inproc();
    for text in ["   ", "\t\n"] {
        let e = c.calibrate(&Request::core(&ac(&base), text)).unwrap_err().to_string();
        assert!(e.contains("needs an instruction") && e.contains("only whitespace"), "{e}");
        let b = ActionChunk::new(10, 7, base.clone()).unwrap();
        let e = local.calibrate(&Request::core(&b, text)).unwrap_err().to_string();
        assert!(e.contains("needs an instruction") && e.contains("only whitespace"), "{e}");
    }
    for (text, unknown) in
        [("xyzzy", true), ("牛乳をバスケットに入れて", true), (INSTRUCTION, false)]
    {
        let r = c.calibrate(&Request::core(&ac(&base), text)).unwrap();
        assert_eq!(r.trace.instruction_unknown != 0, unknown, "{text:?} over the service");
        let b = ActionChunk::new(10, 7, base.clone()).unwrap();
        assert_eq!(
            local.calibrate(&Request::core(&b, text)).unwrap().trace.instruction_unknown,
            unknown,
            "{text:?} in process"
        );
    }
}
