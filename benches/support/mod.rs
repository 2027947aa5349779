//! The benches' harness: p50 and p95 per call, printed as a table; no plots, so no fonts needed.
//!
//! `cargo bench [--bench NAME] [-- WORD...] [--time SECS]` measures every benchmark whose name
//! contains one of the words (all when none is given) for SECS seconds (default 2) after a
//! warm-up; `cargo test --benches` runs each benchmark once, as a smoke test.

use std::time::{Duration, Instant};

/// A sample shorter than this times a batch of calls instead of one: reading the clock costs
/// 20-30 ns, which would otherwise be part of every figure below a few hundred nanoseconds.
const MIN_SAMPLE: Duration = Duration::from_micros(2);
const WARM_UP: Duration = Duration::from_millis(300);
const MIN_SAMPLES: usize = 10;
const MAX_SAMPLES: usize = 200_000;

/// Per-call times of one benchmark, in nanoseconds.
pub struct Stats {
    pub p50: f64,
    pub p95: f64,
    pub mean: f64,
    pub samples: usize,
    /// Calls per sample (each sample is the batch's time divided by this).
    pub batch: usize,
}

pub struct Bench {
    words: Vec<String>,
    measure: bool,
    time: Duration,
    header: bool,
}

impl Bench {
    /// Reads cargo's arguments: `--bench` (set by `cargo bench`) turns measuring on, `--time SECS`
    /// sets the measuring time, other words filter by name; other flags are ignored.
    pub fn from_args() -> Bench {
        let mut bench = Bench {
            words: Vec::new(),
            measure: false,
            time: Duration::from_secs(2),
            header: false,
        };
        let mut args = std::env::args().skip(1);
        while let Some(a) = args.next() {
            match a.as_str() {
                "--bench" => bench.measure = true,
                "--time" => {
                    let v = args.next().unwrap_or_default();
                    let secs: f64 = v
                        .parse()
                        .ok()
                        .filter(|s: &f64| s.is_finite() && *s > 0.0)
                        .unwrap_or_else(|| panic!("--time {v:?}: expected seconds > 0"));
                    bench.time = Duration::from_secs_f64(secs);
                }
                flag if flag.starts_with('-') => {}
                word => bench.words.push(word.to_string()),
            }
        }
        bench
    }

    /// Whether `name` is selected by the filter words.
    pub fn wants(&self, name: &str) -> bool {
        self.words.is_empty() || self.words.iter().any(|w| name.contains(w.as_str()))
    }

    /// Runs `f` (once when not measuring) and prints its row; `None` when the filter skips it.
    pub fn run<R>(&mut self, name: &str, mut f: impl FnMut() -> R) -> Option<Stats> {
        if !self.wants(name) {
            return None;
        }
        if !self.measure {
            std::hint::black_box(f());
            println!("{name} ... ok");
            return None;
        }
        // Warm up, and estimate the cost of a call to size the batches.
        let start = Instant::now();
        let mut calls = 0usize;
        while calls == 0 || start.elapsed() < WARM_UP {
            std::hint::black_box(f());
            calls += 1;
        }
        let per_call = start.elapsed() / calls as u32;
        let batch = if per_call >= MIN_SAMPLE {
            1
        } else {
            (MIN_SAMPLE.as_nanos() / per_call.as_nanos().max(1)) as usize + 1
        };
        let mut samples = Vec::new();
        let start = Instant::now();
        while samples.len() < MAX_SAMPLES
            && (samples.len() < MIN_SAMPLES || start.elapsed() < self.time)
        {
            let t = Instant::now();
            for _ in 0..batch {
                std::hint::black_box(f());
            }
            samples.push(t.elapsed().as_nanos() as f64 / batch as f64);
        }
        Some(self.print(name, Stats::of(samples, batch)))
    }

    // `record`, `measuring` and `time` serve the benches that time samples themselves (ipc); every
    // bench compiles this module.
    #[allow(dead_code)]
    /// Prints the row of samples the caller timed itself (nanoseconds; for what a closure timed
    /// back to back cannot show, such as a wake-up after an idle period).
    pub fn record(&mut self, name: &str, samples: Vec<f64>) -> Option<Stats> {
        if !self.measure {
            println!("{name} ... ok");
            return None;
        }
        Some(self.print(name, Stats::of(samples, 1)))
    }

    /// Whether this run measures (`cargo bench`) or only smoke-tests (`cargo test --benches`).
    #[allow(dead_code)]
    pub fn measuring(&self) -> bool {
        self.measure
    }

    /// The measuring time (`--time`).
    #[allow(dead_code)]
    pub fn time(&self) -> Duration {
        self.time
    }

    fn print(&mut self, name: &str, stats: Stats) -> Stats {
        if !self.header {
            println!(
                "{:<48} {:>10} {:>10} {:>10}  samples x calls",
                "benchmark", "p50", "p95", "mean"
            );
            self.header = true;
        }
        println!(
            "{name:<48} {:>10} {:>10} {:>10}  {} x {}",
            show(stats.p50),
            show(stats.p95),
            show(stats.mean),
            stats.samples,
            stats.batch
        );
        stats
    }
}

impl Stats {
    fn of(mut samples: Vec<f64>, batch: usize) -> Stats {
        samples.sort_by(f64::total_cmp);
        let at = |q: f64| samples[((samples.len() - 1) as f64 * q).round() as usize];
        Stats {
            p50: at(0.50),
            p95: at(0.95),
            mean: samples.iter().sum::<f64>() / samples.len() as f64,
            samples: samples.len(),
            batch,
        }
    }
}

fn show(ns: f64) -> String {
    match ns {
        ns if ns < 1e3 => format!("{ns:.1} ns"),
        ns if ns < 1e6 => format!("{:.2} µs", ns / 1e3),
        ns if ns < 1e9 => format!("{:.2} ms", ns / 1e6),
        ns => format!("{:.2} s", ns / 1e9),
    }
}
