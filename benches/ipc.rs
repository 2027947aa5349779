//! Bench of the shared-memory round trip: the real `bas serve` in its own process (one
//! per wait strategy), the Rust client here; core mode 10 x 7, and a 224 x 224 probe request.

use bas_gate::Request;
use bas_service::{Client, ClientOptions, ProbeMaskArg};
use std::hint::black_box;
use std::process::{Command, Stdio};
use std::time::Duration;

mod support;
use support::Bench;

fn main() {
    let mut b = Bench::from_args();
    let base = bas_core::ActionChunk::new(
        10,
        7,
        (0..70).map(|i| ((i as f32) * 0.37).sin() * 0.5).collect(),
    )
    .unwrap();
    let image: Vec<u8> = (0..224 * 224 * 3).map(|i| (i * 31 % 253) as u8).collect();
    let mask: Vec<u8> = (0..224 * 224).map(|i| u8::from(i % 3 == 0)).collect();
    for wait in ["hybrid", "spin", "event"] {
        let core = format!("ipc_round_trip/core_10x7/{wait}");
        let probe = (wait == "hybrid").then_some("ipc_round_trip/probe_224/hybrid");
        if !b.wants(&core) && !probe.is_some_and(|p| b.wants(p)) {
            continue;
        }
        let service = format!("bas/bench-ipc-{}-{wait}", std::process::id());
        let mut server = Command::new(env!("CARGO_BIN_EXE_bas"))
            .args(["serve", "--service", &service, "--wait", wait])
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let mut client = Client::connect(
            &service,
            ClientOptions { timeout: Duration::from_secs(20), ..ClientOptions::default() },
        )
        .unwrap();
        b.run(&core, || {
            client
                .calibrate(black_box(&Request::core(
                    &base,
                    "pick up the milk and place it in the basket",
                )))
                .unwrap()
        });
        if let Some(probe) = probe {
            b.run(probe, || {
                client
                    .probe(black_box(&image), 224, 224, ProbeMaskArg::Binary(&mask), false)
                    .unwrap()
            });
        }
        drop(client);
        let _ = Command::new("kill").args(["-TERM", &server.id().to_string()]).status();
        let _ = server.wait();
    }
}
