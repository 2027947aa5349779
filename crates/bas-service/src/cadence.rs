//! When each client is next expected. A robot asks for a chunk every 50-200 ms; a server that
//! blocks between chunks pays the vCPU's wake-up (0.3-7 ms on a shared VM) on every one. The
//! `cadence` wait learns each client's period and phase from its arrivals and spins only around
//! the next expected one, so the chunk finds the server awake while the core is free the rest of
//! the time.
//!
//! A client that sleeps to a tick arrives at the tick plus its own wake-up lateness, never
//! before. So the model keeps a grid (an anchor and a period) under the earliest arrivals: an
//! arrival before the grid moves the grid to it, a later one moves it only a little. The spin
//! starts a margin before the next grid point and lasts as long as the arrivals' usual lateness
//! above the grid. An arrival taken after a block is late by the server's own wake-up, which the
//! grid ignores (it follows the earliest arrivals); it also counts as a miss, which widens that
//! client's window until arrivals are caught while spinning again.

use std::collections::HashMap;
use std::hash::Hash;
use std::time::{Duration, Instant};

/// Periods outside this range are not a cadence: shorter ones are back to back (the spin window
/// after each request serves them), longer ones are pauses.
const MIN_PERIOD: Duration = Duration::from_millis(2);
const MAX_PERIOD: Duration = Duration::from_secs(2);
/// Weight of the newest sample in the running period and lateness (exponential averages).
const GAIN: f64 = 0.1;
/// How far an arrival after the grid point pulls the grid toward it.
const DRIFT: f64 = 0.05;
/// A miss adds at least this much to the window; the extra never exceeds a tenth of the period.
const MISS_SLACK: f64 = 1e-3;
/// Each arrival caught while spinning keeps this share of the extra window.
const SLACK_DECAY: f64 = 0.8;

#[derive(Clone, Copy, Debug)]
struct Client {
    last: Instant,
    /// A grid point (at or before the arrivals) and the period, s.
    anchor: Instant,
    period: Option<f64>,
    /// Mean lateness of caught arrivals above the grid, s.
    late: f64,
    /// Extra window after missed arrivals, s.
    slack: f64,
}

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

fn secs(d: f64) -> Duration {
    Duration::from_secs_f64(d.max(0.0))
}

impl<K: Eq + Hash + Copy> Cadence<K> {
    pub fn new(capacity: usize) -> Self {
        Self { clients: HashMap::new(), capacity: capacity.max(1), oversleep: 0.0 }
    }

    /// A request of `client` was taken at `now`, while spinning (`on_time`) or after a block.
    pub fn arrived(&mut self, client: K, now: Instant, on_time: bool) {
        let Some(c) = self.clients.get_mut(&client) else {
            if self.clients.len() >= self.capacity
                && let Some(old) = self.clients.iter().min_by_key(|(_, c)| c.last).map(|(k, _)| *k)
            {
                self.clients.remove(&old);
            }
            let c = Client { last: now, anchor: now, period: None, late: 0.0, slack: 0.0 };
            self.clients.insert(client, c);
            return;
        };
        let dt = now.saturating_duration_since(c.last);
        if dt < MIN_PERIOD {
            return; // right behind the chunk that opened this burst: nothing to learn
        }
        c.last = now;
        if dt > MAX_PERIOD {
            (c.anchor, c.period) = (now, None); // after a pause: learn again
            return;
        }
        let dt = dt.as_secs_f64();
        let Some(period) = c.period else {
            (c.anchor, c.period) = (now, Some(dt));
            return;
        };
        // The period: a running mean of the intervals (the clients' lateness cancels out).
        c.period = Some(period + GAIN * (dt - period));
        // Where `now` falls on the grid: the nearest grid point and how far after it.
        let since = now.saturating_duration_since(c.anchor).as_secs_f64();
        let n = (since / period).round().max(1.0);
        let grid = c.anchor + secs(n * period);
        let r = now.saturating_duration_since(grid).as_secs_f64()
            - grid.saturating_duration_since(now).as_secs_f64();
        if r < 0.0 {
            c.anchor = now; // earlier than the grid: the grid was late
        } else {
            c.anchor = grid + secs(DRIFT * r);
            if on_time {
                c.late += GAIN * (r - c.late);
            }
        }
        c.slack = if on_time {
            c.slack * SLACK_DECAY
        } else {
            (2.0 * c.slack + MISS_SLACK).min(period / 10.0)
        };
    }

    /// A timed block asked to end at `deadline` returned at `now` with nothing to do.
    pub fn woke(&mut self, deadline: Instant, now: Instant) {
        let late = now.saturating_duration_since(deadline).as_secs_f64();
        self.oversleep += GAIN * (late - self.oversleep);
    }

    /// Spin from `min_margin` (plus twice the server's oversleep) before a client's next grid
    /// point until `min_window` or three times its usual lateness (plus its misses' slack)
    /// after.
    pub fn next(&self, now: Instant, min_margin: Duration, min_window: Duration) -> Next {
        let mut best: Option<(Instant, Instant)> = None;
        for c in self.clients.values() {
            let Some(period) = c.period else { continue };
            let margin = min_margin + secs(2.0 * self.oversleep);
            let window = min_window.max(secs(3.0 * c.late)) + secs(c.slack);
            // The first grid point whose window has not ended.
            let since = now.saturating_duration_since(c.anchor).as_secs_f64();
            let mut n = (since / period).floor().max(1.0);
            let mut point = c.anchor + secs(n * period);
            while point + window < now {
                n += 1.0;
                point = c.anchor + secs(n * period);
            }
            // Two periods without a request: the client has paused; do not spin for it.
            if point.saturating_duration_since(c.last) > secs(2.0 * period) + window {
                continue;
            }
            let start = point.checked_sub(margin).unwrap_or(point);
            best = match best {
                Some(b) if b.0 <= start => Some(b),
                _ => Some((start, point + window)),
            };
        }
        match best {
            None => Next::Block,
            Some((start, end)) if now >= start => Next::SpinUntil(end),
            Some((start, _)) => Next::BlockUntil(start),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: Duration = Duration::from_millis(1);
    const US: Duration = Duration::from_micros(1);

    fn close(a: Instant, b: Instant) -> bool {
        a.max(b) - a.min(b) < 5 * US
    }

    #[test]
    fn a_steady_client_is_expected_on_its_grid() {
        let t0 = Instant::now();
        let mut c = Cadence::new(4);
        assert_eq!(c.next(t0, MS, MS), Next::Block, "nothing learnt yet");
        for k in 0..10 {
            c.arrived(1u8, t0 + 50 * k * MS, true);
        }
        let last = t0 + 450 * MS;
        // Right after a chunk: sleep until a margin before the next one.
        let Next::BlockUntil(s) = c.next(last + MS, MS, MS) else { panic!() };
        assert!(close(s, last + 49 * MS), "{:?}", s - last);
        // Inside the window: spin until a window after it.
        let Next::SpinUntil(e) = c.next(last + 49 * MS, MS, MS) else { panic!() };
        assert!(close(e, last + 51 * MS), "{:?}", e - last);
        // Not come by the window's end: expected on the next grid point; two periods of
        // nothing: paused.
        let Next::BlockUntil(s) = c.next(last + 60 * MS, MS, MS) else { panic!() };
        assert!(close(s, last + 99 * MS), "{:?}", s - last);
        assert_eq!(c.next(last + 160 * MS, MS, MS), Next::Block);
    }

    #[test]
    fn the_grid_follows_the_earliest_arrivals_and_the_window_their_lateness() {
        let t0 = Instant::now();
        let mut c = Cadence::new(4);
        // Ticks every 50 ms, each arrival 0-4 ms late (a client's own wake-up), two taken late
        // by the server's wake-up (6 ms, not on time).
        let late = [0, 3, 1, 4, 0, 2, 3, 0, 1, 4, 2, 0, 3, 1, 0, 2, 4, 1, 0, 3];
        for (k, &l) in late.iter().enumerate() {
            let on_time = k != 7 && k != 13;
            let l = if on_time { l } else { 6 };
            c.arrived(9u8, t0 + 50 * k as u32 * MS + l * MS, on_time);
        }
        let last_tick = t0 + 950 * MS;
        let Next::BlockUntil(start) = c.next(last_tick + 20 * MS, MS, MS) else { panic!() };
        let next_tick = last_tick + 50 * MS;
        let early = next_tick.saturating_duration_since(start);
        let after = start.saturating_duration_since(next_tick);
        assert!(early >= 500 * US && after == Duration::ZERO, "starts before the tick: {early:?}");
        assert!(early <= 2 * MS, "but not long before: {early:?}");
        let Next::SpinUntil(end) = c.next(start, MS, MS) else { panic!() };
        let w = end - next_tick;
        assert!((3 * MS..=12 * MS).contains(&w), "covers the usual lateness: {w:?}");
    }

    #[test]
    fn misses_widen_the_window_and_late_wakeups_start_it_earlier() {
        let t0 = Instant::now();
        let window = |c: &Cadence<u8>, last: Instant| {
            let Next::SpinUntil(end) = c.next(last + 50 * MS, MS, MS) else { panic!() };
            (end - (last + 50 * MS)).as_secs_f64() * 1e3
        };
        let mut c = Cadence::new(1);
        for k in 0..5 {
            c.arrived(1u8, t0 + 50 * k * MS, true);
        }
        assert!((window(&c, t0 + 200 * MS) - 1.0).abs() < 0.01);
        let mut last = t0 + 200 * MS;
        for want in [2.0, 4.0, 6.0] {
            last += 50 * MS;
            c.arrived(1u8, last, false);
            assert!((window(&c, last) - want).abs() < 0.01, "{} vs {want}", window(&c, last));
        }
        last += 50 * MS;
        c.arrived(1u8, last, true);
        assert!((window(&c, last) - 5.0).abs() < 0.01, "{}", window(&c, last));
        // A server that wakes 1 ms late starts 2 ms earlier.
        let Next::BlockUntil(before) = c.next(last + MS, MS, MS) else { panic!() };
        for _ in 0..200 {
            c.woke(t0, t0 + MS);
        }
        let Next::BlockUntil(after) = c.next(last + MS, MS, MS) else { panic!() };
        let earlier = (before - after).as_micros();
        assert!((1950..=2000).contains(&earlier), "{earlier}");
    }

    #[test]
    fn the_earliest_client_wins_and_the_model_stays_bounded() {
        let t0 = Instant::now();
        let mut c = Cadence::new(2);
        for k in 0..4 {
            c.arrived(1u8, t0 + 200 * k * MS, true); // 5 Hz, last at 600 ms
            c.arrived(2u8, t0 + 20 * k * MS, true); // 50 Hz, last at 60 ms
        }
        let Next::BlockUntil(s) = c.next(t0 + 61 * MS, MS, MS) else { panic!() };
        assert!(close(s, t0 + 79 * MS));
        c.arrived(3u8, t0 + 601 * MS, true); // a third client evicts the least recently seen (2)
        assert_eq!(c.clients.len(), 2);
        let Next::BlockUntil(s) = c.next(t0 + 602 * MS, MS, MS) else { panic!() };
        assert!(close(s, t0 + 799 * MS));
        // Calls 100 us apart after a chunk teach nothing about the cadence.
        let mut d = Cadence::new(1);
        for k in 0..5 {
            d.arrived(1u8, t0 + 50 * k * MS, true);
            d.arrived(1u8, t0 + 50 * k * MS + 100 * US, true);
        }
        let Next::BlockUntil(s) = d.next(t0 + 201 * MS, MS, MS) else { panic!() };
        assert!(close(s, t0 + 249 * MS), "{:?}", s - t0);
    }
}
