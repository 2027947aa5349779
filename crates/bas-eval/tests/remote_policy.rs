//! A simulated episode driven by a policy server speaking openpi's protocol (`RemotePolicy`),
//! against a scripted openpi server on loopback: what the server is sent, what is executed, and
//! how its failures are reported.

use bas_carrier::policy::{ActError, Observation, Policy, PolicyShape, RemotePolicy};
use bas_eval::rollout::{MaskSource, carrier_episode};
use bas_gate::Mode;
use bas_service::msgpack_numpy as mnp;
use bas_sim::intervention::Condition;
use bas_sim::task::Task;
use bas_sim::view::View;
use rmpv::Value;
use std::net::TcpListener;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tungstenite::Message;

/// What the scripted server does with each observation.
#[derive(Clone, Copy)]
enum Behaviour {
    /// Answers `rows` x 8 actions (float64, as openpi's servers send them): row k is
    /// [0.1 k + 0.01 i for column i], column 0 of row 0 set to 5.0 (out of range).
    Chunk { rows: usize },
    /// Answers with a text frame (openpi's way of reporting its own error).
    Fail,
    /// Never answers.
    Silent,
    /// Answers 6 x 7 actions all equal to the observation's state[0]; the server's very first
    /// observation is answered only after 0.5 s (later than the client waits).
    EchoFirstLate,
}

/// What the server was sent: per observation, its keys in order, the shapes of its arrays, the
/// prompt.
type Seen = Arc<Mutex<Vec<(Vec<String>, Vec<Vec<usize>>, String)>>>;

fn scripted_server(behaviour: Behaviour) -> (String, Seen) {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("ws://{}", listener.local_addr().unwrap());
    let seen: Seen = Arc::default();
    let log = seen.clone();
    let first = Arc::new(std::sync::atomic::AtomicBool::new(true));
    std::thread::spawn(move || {
        for stream in listener.incoming() {
            let Ok(stream) = stream else { return };
            let (log, first) = (log.clone(), first.clone());
            std::thread::spawn(move || {
                let mut ws = tungstenite::accept(stream).unwrap();
                let meta = Value::Map(vec![(Value::from("server"), Value::from("scripted"))]);
                ws.send(Message::Binary(mnp::pack(&meta).into())).unwrap();
                while let Ok(m) = ws.read() {
                    let Message::Binary(b) = m else { continue };
                    let obs = mnp::unpack(&b).unwrap();
                    let Value::Map(entries) = &obs else { panic!("observation is not a map") };
                    let keys =
                        entries.iter().map(|(k, _)| k.as_str().unwrap().to_string()).collect();
                    let shapes = entries
                        .iter()
                        .filter_map(|(_, v)| mnp::as_ndarray(v).ok().map(|a| a.shape))
                        .collect();
                    let prompt = mnp::get(&obs, "prompt").and_then(Value::as_str).unwrap_or("");
                    log.lock().unwrap().push((keys, shapes, prompt.to_string()));
                    let reply = match behaviour {
                        Behaviour::Chunk { rows } => {
                            let mut a: Vec<f32> = (0..rows * 8)
                                .map(|j| 0.1 * (j / 8) as f32 + 0.01 * (j % 8) as f32)
                                .collect();
                            a[0] = 5.0;
                            let answer = Value::Map(vec![(
                                Value::from("actions"),
                                mnp::ndarray_f64(&a, &[rows, 8]),
                            )]);
                            Message::Binary(mnp::pack(&answer).into())
                        }
                        Behaviour::Fail => Message::Text("Traceback: policy exploded".into()),
                        Behaviour::Silent => continue,
                        Behaviour::EchoFirstLate => {
                            let state =
                                mnp::as_ndarray(mnp::get(&obs, "observation/state").unwrap());
                            let tag = state.unwrap().to_f32().unwrap()[0];
                            if first.swap(false, std::sync::atomic::Ordering::SeqCst) {
                                std::thread::sleep(Duration::from_millis(500));
                            }
                            let answer = Value::Map(vec![(
                                Value::from("actions"),
                                mnp::ndarray_f32(&[tag; 42], &[6, 7]),
                            )]);
                            Message::Binary(mnp::pack(&answer).into())
                        }
                    };
                    if ws.send(reply).is_err() {
                        return;
                    }
                }
            });
        }
    });
    (url, seen)
}

fn milk() -> Task {
    Task::load(concat!(env!("CARGO_MANIFEST_DIR"), "/../../assets/tasks/object_milk.toml").as_ref())
        .unwrap()
}

const SHAPE: PolicyShape = PolicyShape { image: 32, horizon: 4, execute: 2, wrist: true };

#[test]
fn an_episode_sends_openpi_observations_and_executes_the_servers_rows() {
    let (url, seen) = scripted_server(Behaviour::Chunk { rows: 6 });
    let policy = RemotePolicy::connect(&url, SHAPE, Duration::from_secs(10)).unwrap();
    assert!(policy.describe().contains(&url), "{}", policy.describe());
    let task = milk();
    let mut view = View::new(32, 32).unwrap();
    let r = carrier_episode(
        &task,
        Condition::Clean,
        7,
        &policy,
        &mut view,
        Mode::Frozen,
        None,
        MaskSource::None,
    )
    .unwrap();
    let seen = seen.lock().unwrap();
    // One observation per chunk, each with openpi's LIBERO keys, the views at the policy's size
    // and the episode's instruction.
    assert_eq!(seen.len(), r.chunks);
    assert_eq!(r.chunks, r.steps.div_ceil(SHAPE.execute));
    for (keys, shapes, prompt) in seen.iter() {
        assert_eq!(
            keys,
            &["observation/image", "observation/wrist_image", "observation/state", "prompt"]
        );
        assert_eq!(shapes, &[vec![32, 32, 3], vec![32, 32, 3], vec![8]]);
        assert_eq!(prompt, &task.instructions.clean);
    }
    // The chunk is the first `horizon` rows and 7 columns of the answer, clamped to [-1, 1].
    let want: Vec<f32> = (0..SHAPE.horizon)
        .flat_map(|k| (0..7).map(move |i| 0.1 * k as f32 + 0.01 * i as f32))
        .enumerate()
        .map(|(j, v)| if j == 0 { 1.0 } else { v })
        .collect();
    assert_eq!(r.first_chunk.len(), want.len());
    for (got, want) in r.first_chunk.iter().zip(&want) {
        assert!((got - want).abs() < 1e-6, "{:?} vs {want:?}", r.first_chunk);
    }
    // Executed: the first `execute` rows of every chunk, each chunk the same answer.
    let executed: Vec<f32> = r.prefix.chunks(7).flat_map(|row| row.to_vec()).collect();
    for (k, row) in executed.chunks(7).enumerate() {
        assert_eq!(row, &want[(k % SHAPE.execute) * 7..][..7], "executed row {k}");
    }
}

#[test]
fn a_servers_failures_are_reported_by_name_and_kind() {
    let obs_rgb = vec![0u8; 32 * 32 * 3];
    let state = [0.0f32; 8];
    let obs = Observation {
        rgb: &obs_rgb,
        wrist: Some(&obs_rgb),
        state: &state,
        instruction: "pick up the milk",
    };
    let err = |b: Behaviour, timeout: Duration| -> String {
        let (url, _) = scripted_server(b);
        let p = RemotePolicy::connect(&url, SHAPE, timeout).unwrap();
        let e = p.act(&obs).unwrap_err();
        let s = e.to_string();
        assert!(s.contains(&url), "{s}");
        s
    };
    let e = err(Behaviour::Fail, Duration::from_secs(5));
    assert!(e.contains("failed: Traceback: policy exploded"), "{e}");
    let e = err(Behaviour::Chunk { rows: 3 }, Duration::from_secs(5));
    assert!(e.contains("3 rows, expected at least the horizon 4"), "{e}");
    let e = err(Behaviour::Silent, Duration::from_millis(300));
    assert!(e.contains("did not answer within 0.3 s"), "{e}");

    // An answer that comes after the timeout is never taken for the next observation's: the
    // policy opens another connection after a failed exchange.
    let (url, _) = scripted_server(Behaviour::EchoFirstLate);
    let p = RemotePolicy::connect(&url, SHAPE, Duration::from_millis(300)).unwrap();
    let ask = |tag: f32| {
        let state = [tag, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        p.act(&Observation { state: &state, ..obs }).map(|c| c.actions)
    };
    assert!(ask(0.25).unwrap_err().to_string().contains("did not answer within 0.3 s"));
    std::thread::sleep(Duration::from_millis(400)); // the late answer is sent meanwhile
    assert_eq!(ask(0.5).unwrap(), vec![0.5; SHAPE.horizon * 7]);
    assert_eq!(ask(0.75).unwrap(), vec![0.75; SHAPE.horizon * 7]);

    // Nothing listening, a bad URL, a shape that cannot run: refused when connecting.
    let closed = TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap();
    let e = RemotePolicy::connect(&format!("ws://{closed}"), SHAPE, Duration::from_secs(1))
        .err()
        .unwrap();
    assert!(
        matches!(e, ActError::Remote(_))
            && e.to_string().contains("connecting to the policy server"),
        "{e}"
    );
    let e = RemotePolicy::connect("wss://example.org:443", SHAPE, Duration::from_secs(1))
        .err()
        .unwrap();
    assert!(
        e.to_string().contains("--policy `wss://example.org:443`: expected ws://HOST:PORT"),
        "{e}"
    );
    let (url, _) = scripted_server(Behaviour::Chunk { rows: 6 });
    let bad = PolicyShape { execute: 5, ..SHAPE };
    let e = RemotePolicy::connect(&url, bad, Duration::from_secs(1)).err().unwrap();
    assert!(e.to_string().contains("1 <= execute <= horizon"), "{e}");
}
