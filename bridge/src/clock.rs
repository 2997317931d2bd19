//! Wall-clock mode (`auv run --clock wall --rate HZ`): the master ticks on a clock instead of
//! as fast as the lockstep goes.
//!
//! Round `k` of a run (a reset, step or hold round) starts at `start + k·period`, an absolute
//! deadline from the first round, so sleep errors never accumulate. The master sleeps until
//! 0.3 ms before the deadline and spins the rest (sleep alone overshoots by the timer slack).
//! Within the period:
//! - the agent (an external agent peer) must answer by `start of round + agent budget` (half
//!   the period); a late agent gets the declared fallback, a `hold` control: the vehicle keeps
//!   station, everything else advances, and the tick is evaluated as usual. Its late action is
//!   dropped and counted when it comes, never applied to a later tick (the vehicle reads only
//!   the master's decision, on `action/lockstep`);
//! - an external source must answer within its staleness bound, at most three quarters of the
//!   period; a late one follows `--on-missing` ([`crate::hil`]);
//! - every output must be in before the next round's deadline; a round that ends later is a
//!   missed deadline, and the next round starts at the next slot still ahead (the slots in
//!   between are skipped and counted: no burst of catch-up ticks).

use std::time::{Duration, Instant};

/// The clock of a wall-clock run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WallClock {
    pub period: Duration,
}

impl WallClock {
    /// `rate_hz` ticks per second; an error for a rate that is not finite and positive, or
    /// above 1 kHz (the master's sleep granularity).
    pub fn from_rate(rate_hz: f64) -> Result<Self, String> {
        if !(rate_hz.is_finite() && rate_hz > 0.0 && rate_hz <= 1000.0) {
            return Err(format!("--rate {rate_hz}: give a rate in (0, 1000] Hz"));
        }
        Ok(Self {
            period: Duration::from_secs_f64(1.0 / rate_hz),
        })
    }

    pub fn rate_hz(&self) -> f64 {
        1.0 / self.period.as_secs_f64()
    }

    /// How long after the start of a round the agent's actions must be in.
    pub fn agent_budget(&self) -> Duration {
        self.period / 2
    }

    /// The longest wait for an external source's input in this mode.
    pub fn staleness(&self, bound: Duration) -> Duration {
        bound.min(self.period * 3 / 4)
    }
}

/// Spin this long before a deadline instead of sleeping (the OS sleep overshoots by its timer
/// slack). The spin does not yield: on a loaded machine a yield hands the core to a busy
/// process for a whole time slice (milliseconds).
const SPIN: Duration = Duration::from_micros(300);

/// The state of the clock over a run.
#[derive(Debug, Clone)]
pub struct ClockState {
    pub clock: WallClock,
    start: Option<Instant>,
    /// The slot of the current round.
    slot: u64,
    /// When the current round should end (the next slot).
    end: Option<Instant>,
    pub report: ClockReport,
    jitter_us: Vec<u32>,
    /// When the current round started.
    began: Option<Instant>,
    round_us: Vec<u32>,
}

/// What the clock saw, as in `auv run --json`'s `clock`.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ClockReport {
    pub mode: &'static str,
    pub rate_hz: f64,
    /// Rounds started on the clock (resets, steps and holds).
    pub ticks: u64,
    /// Ticks whose agent missed its budget and got the hold fallback.
    pub late_agent: u64,
    /// Agent answers that came after their tick was given up, dropped.
    pub late_dropped: u64,
    /// Rounds that ended after the next round's deadline.
    pub missed_deadlines: u64,
    /// Slots skipped after a missed deadline.
    pub skipped_slots: u64,
    /// How late each round started after its deadline, µs.
    pub jitter_us: Jitter,
    /// How long each complete round took from its deadline to its last output, µs (the
    /// margin to the next deadline is the period minus this).
    pub round_us: Jitter,
}

#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct Jitter {
    pub p50: u64,
    pub p99: u64,
    pub max: u64,
}

impl Jitter {
    /// Nearest-rank percentiles of `v` (µs).
    pub fn of(v: &[u32]) -> Self {
        if v.is_empty() {
            return Self::default();
        }
        let mut s = v.to_vec();
        s.sort_unstable();
        let rank = |p: f64| s[((p * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1] as u64;
        Self {
            p50: rank(0.50),
            p99: rank(0.99),
            max: *s.last().expect("not empty") as u64,
        }
    }
}

impl ClockState {
    pub fn new(clock: WallClock) -> Self {
        Self {
            clock,
            start: None,
            slot: 0,
            end: None,
            report: ClockReport {
                mode: "wall",
                rate_hz: clock.rate_hz(),
                ..ClockReport::default()
            },
            jitter_us: Vec::new(),
            began: None,
            round_us: Vec::new(),
        }
    }

    /// Waits for the next round's deadline and returns it (the round's start).
    pub fn wait_slot(&mut self) -> Instant {
        let p = self.clock.period;
        let now = Instant::now();
        let start = *self.start.get_or_insert(now);
        if self.report.ticks > 0 {
            self.slot += 1;
        }
        let mut at = start + p * self.slot as u32;
        if at < now {
            // The previous round overran: the next slot still ahead.
            let ahead = ((now - start).as_nanos().div_ceil(p.as_nanos())) as u64;
            self.report.skipped_slots += ahead - self.slot;
            self.slot = ahead;
            at = start + p * self.slot as u32;
        }
        sleep_until(at);
        let late = Instant::now().saturating_duration_since(at);
        self.jitter_us
            .push(late.as_micros().min(u32::MAX as u128) as u32);
        self.report.ticks += 1;
        self.end = Some(at + p);
        self.began = Some(at);
        at
    }

    /// The round has all its outputs: counts a missed deadline when it ended too late.
    pub fn round_done(&mut self) {
        let now = Instant::now();
        if self.end.is_some_and(|e| now > e) {
            self.report.missed_deadlines += 1;
        }
        if let Some(b) = self.began.take() {
            let d = now.saturating_duration_since(b).as_micros();
            self.round_us.push(d.min(u32::MAX as u128) as u32);
        }
    }

    pub fn report(&self) -> ClockReport {
        let mut r = self.report.clone();
        r.jitter_us = Jitter::of(&self.jitter_us);
        r.round_us = Jitter::of(&self.round_us);
        r
    }
}

/// Sleeps until `at`: the OS sleep up to [`SPIN`] before, then a spin.
pub fn sleep_until(at: Instant) {
    let now = Instant::now();
    if at > now + SPIN {
        std::thread::sleep(at - now - SPIN);
    }
    while Instant::now() < at {
        std::hint::spin_loop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_nearest_rank() {
        let v: Vec<u32> = (1..=100).collect();
        let j = Jitter::of(&v);
        assert_eq!((j.p50, j.p99, j.max), (50, 99, 100));
        assert_eq!(Jitter::of(&[]).max, 0);
    }

    #[test]
    fn a_rate_must_be_positive_and_at_most_1khz() {
        assert!(WallClock::from_rate(0.0).is_err());
        assert!(WallClock::from_rate(f64::NAN).is_err());
        assert!(WallClock::from_rate(2000.0).is_err());
        assert_eq!(
            WallClock::from_rate(10.0).unwrap().period,
            Duration::from_millis(100)
        );
    }

    #[test]
    fn an_overrun_skips_to_the_next_slot_ahead() {
        let mut c = ClockState::new(WallClock::from_rate(200.0).unwrap());
        c.wait_slot();
        std::thread::sleep(Duration::from_millis(12));
        c.round_done();
        c.wait_slot();
        let r = c.report();
        assert_eq!(r.missed_deadlines, 1);
        assert!(r.skipped_slots >= 1, "{r:?}");
        assert_eq!(r.ticks, 2);
    }
}
