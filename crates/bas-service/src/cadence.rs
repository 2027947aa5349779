//! When each client is next expected. A robot asks for a chunk every 50-200 ms; a server that
//! blocks between chunks pays the vCPU's wake-up (0.3-7 ms on a shared VM) on every one. The
//! `cadence` wait learns each client's period from its arrivals and spins only around the next
//! expected one, so the chunk finds the server awake while the core is free the rest of the time.
//!
//! An arrival is timed when the server takes the request. Taken while spinning, that is when it
//! came; taken after a block, it is late by the wake-up, and so is the next expected arrival: a
//! miss widens that client's margin (doubling), and each arrival caught while spinning narrows
//! it again.
//!
//! A client may also say when its next chunk comes (`Client::prepare`, sent when its carrier's
//! inference starts, so after its own wake-up): from its first hint on, that client is expected
//! at its hints only, which scatter by the inference's jitter instead of the client's sleep.

use std::collections::HashMap;
use std::hash::Hash;
use std::time::{Duration, Instant};

/// Periods outside this range are not a cadence: shorter ones are back to back (the spin window
/// after each request serves them), longer ones are pauses.
const MIN_PERIOD: Duration = Duration::from_millis(2);
const MAX_PERIOD: Duration = Duration::from_secs(2);
/// Weight of the newest interval in the running period and jitter (an exponential average).
const GAIN: f64 = 0.2;

#[derive(Clone, Copy, Debug)]
struct Client {
    last: Instant,
    /// Running period and mean absolute deviation from it, in seconds.
    period: Option<f64>,
    jitter: f64,
    /// Extra margin after missed arrivals, s.
    slack: f64,
    /// When the client said its next request comes (cleared by the request).
    hint: Option<Instant>,
    /// The client sends hints: it is expected at them, not a period after its last request.
    hinted: bool,
}

/// A miss adds at least this much slack; the slack never exceeds half the period.
const MISS_SLACK: f64 = 1e-3;
/// Each arrival caught while spinning keeps this share of the slack.
const SLACK_DECAY: f64 = 0.9;
/// The most slack a hinted client without a learnt period gets, s.
const MAX_HINT_SLACK: f64 = 0.02;

/// The arrival model: one entry per client, at most `capacity` (the least recently seen goes).
#[derive(Debug)]
pub struct Cadence<K> {
    clients: HashMap<K, Client>,
    capacity: usize,
    /// How late a timed block returns past its deadline (a running mean, seconds).
    oversleep: f64,
}

/// What the server does next.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Next {
    /// No client is due: block as long as the poll interval allows (a request still wakes it).
    Block,
    /// A client is due later: block until this instant, then look again.
    BlockUntil(Instant),
    /// A client is due about now: spin until this instant.
    SpinUntil(Instant),
}

impl<K: Eq + Hash + Copy> Cadence<K> {
    pub fn new(capacity: usize) -> Self {
        Self { clients: HashMap::new(), capacity: capacity.max(1), oversleep: 0.0 }
    }

    /// A request of `client` was taken at `now`, while spinning (`on_time`) or after a block.
    pub fn arrived(&mut self, client: K, now: Instant, on_time: bool) {
        if let Some(c) = self.clients.get_mut(&client) {
            let dt = now.saturating_duration_since(c.last);
            c.last = now;
            let expected = c.period.is_some() || c.hint.take().is_some();
            if expected {
                let cap = c.period.map_or(MAX_HINT_SLACK, |p| p / 2.0);
                c.slack = if on_time {
                    c.slack * SLACK_DECAY
                } else {
                    (2.0 * c.slack + MISS_SLACK).min(cap)
                };
            }
            if !(MIN_PERIOD..=MAX_PERIOD).contains(&dt) {
                // Back to back or after a pause: keep what was learnt, but do not learn from it.
                return;
            }
            let dt = dt.as_secs_f64();
            match c.period {
                None => c.period = Some(dt),
                Some(p) => {
                    c.jitter += GAIN * ((dt - p).abs() - c.jitter);
                    c.period = Some(p + GAIN * (dt - p));
                }
            }
            return;
        }
        self.insert(client, now);
    }

    fn insert(&mut self, client: K, now: Instant) -> &mut Client {
        if !self.clients.contains_key(&client)
            && self.clients.len() >= self.capacity
            && let Some(oldest) = self.clients.iter().min_by_key(|(_, c)| c.last).map(|(k, _)| *k)
        {
            self.clients.remove(&oldest);
        }
        self.clients.entry(client).or_insert(Client {
            last: now,
            period: None,
            jitter: 0.0,
            slack: 0.0,
            hint: None,
            hinted: false,
        })
    }

    /// `client` said at `now` that its next request comes at `at`.
    pub fn expect(&mut self, client: K, now: Instant, at: Instant) {
        let c = self.insert(client, now);
        c.hint = Some(at);
        c.hinted = true;
    }

    /// When `client` said its next request comes (None: no hint outstanding).
    pub fn hint(&self, client: &K) -> Option<Instant> {
        self.clients.get(client).and_then(|c| c.hint)
    }

    /// A timed block asked to end at `deadline` returned at `now` with nothing to do.
    pub fn woke(&mut self, deadline: Instant, now: Instant) {
        let late = now.saturating_duration_since(deadline).as_secs_f64();
        self.oversleep += GAIN * (late - self.oversleep);
    }

    /// Spin from `margin` before a client's expected arrival until `window` after it, where
    /// margin covers the wake-up's lateness, the client's jitter and its misses.
    pub fn next(&self, now: Instant, min_margin: Duration, min_window: Duration) -> Next {
        let mut best: Option<(Instant, Instant)> = None;
        for c in self.clients.values() {
            if c.hinted {
                // Expected at its hint, give or take the wake-up's lateness and its misses.
                let Some(at) = c.hint else { continue };
                let slack = Duration::from_secs_f64(c.slack);
                let margin = min_margin + Duration::from_secs_f64(2.0 * self.oversleep) + slack;
                let end = at + min_window + slack;
                if now <= end {
                    best = earliest(best, (at.checked_sub(margin).unwrap_or(at), end));
                }
                continue;
            }
            let Some(period) = c.period else { continue };
            let period = Duration::from_secs_f64(period);
            let spread = Duration::from_secs_f64(3.0 * c.jitter);
            let margin =
                min_margin.max(spread) + Duration::from_secs_f64(2.0 * self.oversleep + c.slack);
            let mut expected = c.last + period;
            let mut end = expected + min_window.max(spread);
            if now > end {
                // Not come this time: expected a period later. Missed by a period more, the
                // client has paused: do not spin for it.
                (expected, end) = (expected + period, end + period);
                if now > end {
                    continue;
                }
            }
            let start = expected.checked_sub(margin).unwrap_or(expected);
            best = earliest(best, (start, end));
        }
        match best {
            None => Next::Block,
            Some((start, end)) if now >= start => Next::SpinUntil(end),
            Some((start, _)) => Next::BlockUntil(start),
        }
    }
}

fn earliest(a: Option<(Instant, Instant)>, b: (Instant, Instant)) -> Option<(Instant, Instant)> {
    match a {
        Some(a) if a.0 <= b.0 => Some(a),
        _ => Some(b),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: Duration = Duration::from_millis(1);

    #[test]
    fn a_client_that_hints_is_expected_at_its_hints_only() {
        let t0 = Instant::now();
        let mut c = Cadence::new(4);
        c.expect(1u8, t0, t0 + 30 * MS);
        assert_eq!(c.hint(&1u8), Some(t0 + 30 * MS));
        assert_eq!(c.next(t0 + MS, MS, MS), Next::BlockUntil(t0 + 29 * MS));
        assert_eq!(c.next(t0 + 29 * MS, MS, MS), Next::SpinUntil(t0 + 31 * MS));
        // The request clears the hint; a steady period is not used for a hinting client.
        for k in 1..6 {
            c.arrived(1u8, t0 + 30 * k * MS, true);
        }
        assert_eq!(c.hint(&1u8), None, "the request took its hint");
        assert_eq!(c.next(t0 + 151 * MS, MS, MS), Next::Block);
        // A hinted request taken after a block widens the margin and the window by the slack.
        c.expect(1u8, t0 + 160 * MS, t0 + 200 * MS);
        c.arrived(1u8, t0 + 203 * MS, false);
        c.expect(1u8, t0 + 210 * MS, t0 + 250 * MS);
        assert_eq!(c.next(t0 + 211 * MS, MS, MS), Next::BlockUntil(t0 + 248 * MS));
        assert_eq!(c.next(t0 + 248 * MS, MS, MS), Next::SpinUntil(t0 + 252 * MS));
        // A hint that passed without its request is not waited for.
        assert_eq!(c.next(t0 + 253 * MS, MS, MS), Next::Block);
    }

    #[test]
    fn a_steady_client_is_expected_one_period_after_its_last_chunk() {
        let t0 = Instant::now();
        let mut c = Cadence::new(4);
        assert_eq!(c.next(t0, MS, MS), Next::Block, "nothing learnt yet");
        for k in 0..10 {
            c.arrived(1u8, t0 + 50 * k * MS, true);
        }
        let last = t0 + 450 * MS;
        // Right after a chunk: sleep until a margin before the next one.
        assert_eq!(c.next(last + MS, MS, MS), Next::BlockUntil(last + 49 * MS));
        // Inside the window: spin until a window after it.
        assert_eq!(c.next(last + 49 * MS, MS, MS), Next::SpinUntil(last + 51 * MS));
        // Missed by a little: expect it a period later; missed by a period and more: paused.
        assert_eq!(c.next(last + 60 * MS, MS, MS), Next::BlockUntil(last + 99 * MS));
        assert_eq!(c.next(last + 99 * MS, MS, MS), Next::SpinUntil(last + 101 * MS));
        assert_eq!(c.next(last + 120 * MS, MS, MS), Next::Block);
    }

    #[test]
    fn arrivals_taken_after_a_block_widen_the_margin_and_caught_ones_narrow_it() {
        let t0 = Instant::now();
        let mut c = Cadence::new(1);
        let margin = |c: &Cadence<u8>, last: Instant| {
            let Next::BlockUntil(start) = c.next(last + MS, MS, MS) else { panic!() };
            (last + 50 * MS - start).as_secs_f64() * 1e3
        };
        for k in 0..5 {
            c.arrived(1u8, t0 + 50 * k * MS, true);
        }
        let mut last = t0 + 200 * MS;
        assert!((margin(&c, last) - 1.0).abs() < 1e-6);
        // Three requests taken late (after a block): 1 + 1, 1 + 3, 1 + 7 ms of margin.
        for (k, want) in [(5, 2.0), (6, 4.0), (7, 8.0)] {
            last = t0 + 50 * k * MS;
            c.arrived(1u8, last, false);
            assert!((margin(&c, last) - want).abs() < 1e-6, "{} vs {want}", margin(&c, last));
        }
        // Caught while spinning: the extra margin shrinks by a tenth each time.
        last += 50 * MS;
        c.arrived(1u8, last, true);
        assert!((margin(&c, last) - (1.0 + 6.3)).abs() < 1e-6, "{}", margin(&c, last));
    }

    #[test]
    fn jitter_and_late_wakeups_widen_the_window_and_back_to_back_calls_teach_nothing() {
        let t0 = Instant::now();
        let mut c = Cadence::new(4);
        let mut t = t0;
        for k in 0..40 {
            c.arrived(7u8, t, true);
            t += if k % 2 == 0 { 46 * MS } else { 54 * MS };
        }
        let last = t - 54 * MS;
        let Next::BlockUntil(start) = c.next(last + MS, MS, MS) else { panic!() };
        let expected = last + 50 * MS;
        let margin = expected - start;
        assert!((9 * MS..=15 * MS).contains(&margin), "3 x jitter of about 4 ms: {margin:?}");
        // Calls 100 us apart change neither the period nor the jitter.
        for k in 1..5 {
            c.arrived(7u8, last + Duration::from_micros(100 * k), true);
        }
        let now = last + Duration::from_micros(400);
        let Next::BlockUntil(s2) = c.next(now + MS, MS, MS) else { panic!() };
        assert_eq!(s2, start + Duration::from_micros(400), "the last arrival moved, nothing else");
        // A server that wakes 1 ms late starts 2 ms earlier.
        let mut d = Cadence::new(1);
        for k in 0..5 {
            d.arrived(1u8, t0 + 20 * k * MS, true);
        }
        let before = d.next(t0 + 81 * MS, MS, MS);
        for _ in 0..100 {
            d.woke(t0, t0 + MS);
        }
        let after = d.next(t0 + 81 * MS, MS, MS);
        let (Next::BlockUntil(b), Next::BlockUntil(a)) = (before, after) else { panic!() };
        let earlier = b - a;
        assert!((1900..=2000).contains(&earlier.as_micros()), "{earlier:?}");
    }

    #[test]
    fn the_earliest_client_wins_and_the_model_stays_bounded() {
        let t0 = Instant::now();
        let mut c = Cadence::new(2);
        for k in 0..4 {
            c.arrived(1u8, t0 + 200 * k * MS, true); // 5 Hz, last at 600 ms
            c.arrived(2u8, t0 + 20 * k * MS, true); // 50 Hz, last at 60 ms
        }
        assert_eq!(c.next(t0 + 61 * MS, MS, MS), Next::BlockUntil(t0 + 79 * MS));
        c.arrived(3u8, t0 + 601 * MS, true); // a third client evicts the least recently seen (2)
        assert_eq!(c.clients.len(), 2);
        assert_eq!(c.next(t0 + 602 * MS, MS, MS), Next::BlockUntil(t0 + 799 * MS));
    }
}
