//! Criterion bench of the shared-memory round trip: the real `bas serve` in its own process (one
//! per wait strategy), the Rust client here; core mode 10 x 7, and a 224 x 224 probe request.

use bas_service::{CalibrateCall, Client, ClientOptions, ProbeMaskArg};
use criterion::{Criterion, criterion_group, criterion_main};
use std::hint::black_box;
use std::process::{Command, Stdio};
use std::time::Duration;

fn ipc_round_trip(c: &mut Criterion) {
    let base: Vec<f32> = (0..70).map(|i| ((i as f32) * 0.37).sin() * 0.5).collect();
    let image: Vec<u8> = (0..224 * 224 * 3).map(|i| (i * 31 % 253) as u8).collect();
    let mask: Vec<u8> = (0..224 * 224).map(|i| u8::from(i % 3 == 0)).collect();
    let mut g = c.benchmark_group("ipc_round_trip");
    for wait in ["hybrid", "spin", "event"] {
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
        g.bench_function(format!("core_10x7/{wait}"), |b| {
            b.iter(|| {
                client
                    .calibrate(black_box(&CalibrateCall::core(
                        &base,
                        10,
                        7,
                        "pick up the milk and place it in the basket",
                    )))
                    .unwrap()
            })
        });
        if wait == "hybrid" {
            g.bench_function("probe_224/hybrid", |b| {
                b.iter(|| {
                    client
                        .probe(black_box(&image), 224, 224, ProbeMaskArg::Binary(&mask), false)
                        .unwrap()
                })
            });
        }
        drop(client);
        let _ = Command::new("kill").args(["-TERM", &server.id().to_string()]).status();
        let _ = server.wait();
    }
    g.finish();
}

criterion_group! { name = benches; config = Criterion::default().warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(3)); targets = ipc_round_trip }
criterion_main!(benches);
