//! Jobs on worker threads, each with its own state (a renderer, a carrier, a service client).

/// Runs `jobs` on `workers` threads, each with its own state from `init` (a renderer, a carrier,
/// a service client: none of them is shared). Results come back to the caller's thread in
/// completion order through `done`, which may stop the run by returning false (jobs already
/// running still report, at most two per worker).
///
/// Every worker is joined explicitly before this returns: an implicit scope join does not wait for
/// a thread's thread-local destructors (rust-lang/rust#116179), and Mesa's lavapipe still ran its
/// own on a worker while `exit` tore the process down, about once in 450 short campaigns
/// ("double free or corruption" after the report was printed).
pub fn run_parallel<J: Send + Sync, S, R: Send, E: Send>(
    jobs: &[J],
    workers: usize,
    init: impl Fn() -> Result<S, E> + Sync,
    work: impl Fn(&mut S, &J) -> R + Sync,
    mut done: impl FnMut(usize, R) -> bool,
) -> Result<(), E> {
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    let next = AtomicUsize::new(0);
    let stop = AtomicBool::new(false);
    // A rendezvous channel: a worker is at most one job ahead of the caller, so a stop is prompt.
    let (tx, rx) = std::sync::mpsc::sync_channel::<Result<(usize, R), E>>(0);
    std::thread::scope(|s| {
        // No jobs, no workers: `init` may need what only a run with work sets up (servers).
        let handles: Vec<_> = (0..workers.max(1).min(jobs.len()))
            .map(|_| {
                let tx = tx.clone();
                let (next, stop, init, work) = (&next, &stop, &init, &work);
                s.spawn(move || {
                    let mut state = match init() {
                        Ok(st) => st,
                        Err(e) => {
                            let _ = tx.send(Err(e));
                            return;
                        }
                    };
                    while !stop.load(Ordering::Relaxed) {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        let Some(job) = jobs.get(i) else { break };
                        if tx.send(Ok((i, work(&mut state, job)))).is_err() {
                            break;
                        }
                    }
                })
            })
            .collect();
        drop(tx);
        let mut result = Ok(());
        for msg in rx.iter() {
            match msg {
                Ok((i, r)) => {
                    if !done(i, r) {
                        stop.store(true, Ordering::Relaxed);
                    }
                }
                Err(e) => {
                    stop.store(true, Ordering::Relaxed);
                    result = Err(e);
                    break;
                }
            }
        }
        // Unblock workers waiting to send (the receiver is gone), then wait for each to exit.
        drop(rx);
        for h in handles {
            if let Err(panic) = h.join() {
                std::panic::resume_unwind(panic);
            }
        }
        result
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_parallel_starts_no_worker_without_jobs() {
        let r = run_parallel(&[] as &[u64], 2, || Err::<(), _>("init ran"), |_, _| 0, |_, _| true);
        assert_eq!(r, Ok(()));
    }

    #[test]
    fn run_parallel_returns_every_result_once_and_stops_when_asked() {
        let jobs: Vec<u64> = (0..50).collect();
        let mut seen = [0; 50];
        run_parallel(
            &jobs,
            3,
            || Ok::<_, String>(0u64),
            |calls, j| {
                *calls += 1;
                j * j
            },
            |i, r| {
                assert_eq!(r, jobs[i] * jobs[i]);
                seen[i] += 1;
                true
            },
        )
        .unwrap();
        assert!(seen.iter().all(|&n| n == 1));
        let mut got = 0;
        run_parallel(
            &jobs,
            2,
            || Ok::<_, String>(()),
            |_, j| *j,
            |_, _| {
                got += 1;
                got < 5
            },
        )
        .unwrap();
        assert!((5..=9).contains(&got), "stopped after {got} (at most two more per worker)");
        let e = run_parallel(
            &jobs,
            2,
            || Err::<(), _>("no renderer".to_string()),
            |_, j| *j,
            |_, _| true,
        )
        .unwrap_err();
        assert_eq!(e, "no renderer");
    }
}
