//! Bench of the shared-memory round trip: the real `bas serve` in its own process (one
//! per wait strategy), the Rust client here; core mode 10 x 7, and a 224 x 224 probe request.
//!
//! And the wake-up a blocked server pays when a chunk comes after an idle period (is
//! the futex doorbell faster than iceoryx2's event?):
//! `wake_after_idle/{spin,futex,iceoryx2_event}/P ms`, the time from the notify to the waiting
//! thread running again, after P ms of idling.

use bas_gate::Request;
use bas_service::doorbell::Doorbell;
use bas_service::{Client, ClientOptions, ProbeMaskArg};
use std::hint::black_box;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};
use std::time::{Duration, Instant};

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
    for idle_ms in [20u64, 50, 200] {
        for how in [Wake::Spin, Wake::Futex, Wake::Event] {
            let name = format!("wake_after_idle/{}/{idle_ms} ms", how.name());
            if b.wants(&name) {
                // Idle 1 ms twice when only smoke-testing.
                let (idle, n) = if b.measuring() {
                    let n = (b.time().as_millis() as u64 / idle_ms).max(20);
                    (Duration::from_millis(idle_ms), n as usize)
                } else {
                    (Duration::from_millis(1), 2)
                };
                let samples = wake_after_idle(how, idle, n);
                b.record(&name, samples);
            }
        }
    }
}

#[derive(Clone, Copy)]
enum Wake {
    /// The waiter busy-polls (the floor: a cache line moving between cores).
    Spin,
    /// The futex doorbell `bas serve` sleeps on (`bas_service::doorbell`).
    Futex,
    /// An iceoryx2 event, as `bas serve` blocks on (a Unix datagram socket under a bit set).
    Event,
}

impl Wake {
    fn name(self) -> &'static str {
        match self {
            Wake::Spin => "spin",
            Wake::Futex => "futex",
            Wake::Event => "iceoryx2_event",
        }
    }
}

/// `n` wake-ups after `idle` each: the nanoseconds from the notify to the woken thread's clock.
fn wake_after_idle(how: Wake, idle: Duration, n: usize) -> Vec<f64> {
    use iceoryx2::prelude::*;
    let epoch = Instant::now();
    let word = Arc::new(AtomicU32::new(0)); // the round number the waiter waits for
    let woke_at = Arc::new(AtomicU64::new(0)); // ns after epoch, 0 until the waiter ran
    let node = NodeBuilder::new().create::<ipc_threadsafe::Service>().unwrap();
    let name = format!("bas/bench-wake-{}", std::process::id());
    let events =
        node.service_builder(&name.as_str().try_into().unwrap()).event().open_or_create().unwrap();
    let listener = events.listener_builder().create().unwrap();
    let notifier = events.notifier_builder().create().unwrap();
    let bell = Arc::new(Doorbell::create(&name).unwrap());
    let waiter = {
        let (word, woke_at, bell) = (word.clone(), woke_at.clone(), bell.clone());
        std::thread::spawn(move || {
            for round in 1..=n as u32 {
                match how {
                    Wake::Spin => {
                        while word.load(Ordering::Acquire) < round {
                            std::hint::spin_loop();
                        }
                    }
                    Wake::Futex => {
                        while word.load(Ordering::Acquire) < round {
                            let armed = bell.arm();
                            if word.load(Ordering::Acquire) < round {
                                bell.sleep(armed, Duration::from_secs(10));
                            }
                        }
                    }
                    Wake::Event => {
                        let _ = listener.blocking_wait(|_| {});
                    }
                }
                woke_at.store(epoch.elapsed().as_nanos() as u64, Ordering::Release);
            }
        })
    };
    let mut samples = Vec::with_capacity(n);
    for round in 1..=n as u32 {
        std::thread::sleep(idle);
        woke_at.store(0, Ordering::Release);
        let sent = epoch.elapsed().as_nanos() as u64;
        match how {
            Wake::Spin => word.store(round, Ordering::Release),
            Wake::Futex => {
                word.store(round, Ordering::Release);
                bell.ring();
            }
            Wake::Event => {
                notifier.notify().unwrap();
            }
        }
        let woke = loop {
            match woke_at.load(Ordering::Acquire) {
                0 => std::hint::spin_loop(),
                t => break t,
            }
        };
        samples.push(woke.saturating_sub(sent) as f64);
    }
    waiter.join().unwrap();
    samples
}
