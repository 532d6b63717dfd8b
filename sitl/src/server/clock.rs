//! Pacing: how vehicle time maps onto wall-clock time.
//!
//! Vehicle time is the simulation's own clock ([`crate::Sim::time_s`]); every
//! MAVLink timestamp comes from it, so a run at any speed is the same flight.
//! The [`Pacer`] only decides when, in wall-clock time, the next control step
//! may start: at `start + t_vehicle / factor` for a speed factor, or at once
//! for `max`.
//!
//! Promise: the schedule is absolute (no drift accumulates from late
//! wake-ups). When the process falls more than [`Pacer::MAX_LAG`] behind
//! (a stalled machine), the schedule is re-anchored instead of bursting to
//! catch up, and the step is counted as late.
//!
//! The waiting itself is done by a [`Ticker`], which finishes each wait with
//! the kernel's high-resolution timer, because tokio's timer wheel has 1 ms
//! resolution, which alone would be half the jitter budget of a 100 Hz stream.

use std::fmt;
use std::str::FromStr;
use std::time::Duration;

use tokio::time::Instant;

/// How fast vehicle time runs against wall-clock time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Speed {
    /// `factor` vehicle seconds per wall second (1 = real time).
    Factor(f64),
    /// As fast as the machine allows, still servicing the link every step.
    Max,
}

impl Default for Speed {
    fn default() -> Self {
        Speed::Factor(1.0)
    }
}

impl fmt::Display for Speed {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Speed::Factor(x) => write!(f, "{x}"),
            Speed::Max => write!(f, "max"),
        }
    }
}

/// A speed that is neither `max` nor a positive finite number.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("speed `{0}`: expected `max` or a positive number (1 = real time, 10 = ten times faster)")]
pub struct SpeedError(pub String);

impl FromStr for Speed {
    type Err = SpeedError;

    fn from_str(s: &str) -> Result<Speed, SpeedError> {
        let t = s.trim();
        if t.eq_ignore_ascii_case("max") {
            return Ok(Speed::Max);
        }
        match t.parse::<f64>() {
            Ok(x) if x.is_finite() && x > 0.0 && x <= 1e6 => Ok(Speed::Factor(x)),
            _ => Err(SpeedError(s.to_string())),
        }
    }
}

/// Wall-clock deadlines for vehicle times.
#[derive(Debug, Clone)]
pub struct Pacer {
    speed: Speed,
    /// Wall time of vehicle time 0 (moved forward when re-anchored).
    anchor: Instant,
    late_steps: u64,
    /// How late each wake-up was, and the change of that from one step to
    /// the next (= the error of a per-step stream's send interval).
    lateness: Histogram,
    interval_error: Histogram,
    previous_late: Option<Duration>,
}

/// Durations in 10 µs bins up to 50 ms (the last bin holds everything longer).
#[derive(Debug, Clone)]
pub struct Histogram {
    bins: Vec<u64>,
    count: u64,
    max: Duration,
}

impl Default for Histogram {
    fn default() -> Self {
        Histogram {
            bins: vec![0; Self::BINS],
            count: 0,
            max: Duration::ZERO,
        }
    }
}

impl Histogram {
    const BIN: Duration = Duration::from_micros(10);
    const BINS: usize = 5000;

    /// Count one duration.
    pub fn add(&mut self, d: Duration) {
        let i = ((d.as_nanos() / Self::BIN.as_nanos()) as usize).min(Self::BINS - 1);
        self.bins[i] += 1;
        self.count += 1;
        self.max = self.max.max(d);
    }

    /// Number counted.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// Upper edge of the bin holding quantile `q` (0..1), `None` when empty.
    pub fn quantile(&self, q: f64) -> Option<Duration> {
        if self.count == 0 {
            return None;
        }
        let rank = ((self.count as f64 * q).ceil() as u64).clamp(1, self.count);
        let mut seen = 0;
        for (i, &n) in self.bins.iter().enumerate() {
            seen += n;
            if seen >= rank {
                return Some((Self::BIN * (i as u32 + 1)).min(self.max));
            }
        }
        Some(self.max)
    }

    /// Largest duration counted.
    pub fn max(&self) -> Duration {
        self.max
    }
}

impl Pacer {
    /// Falling further behind than this re-anchors the schedule.
    pub const MAX_LAG: Duration = Duration::from_millis(100);

    /// A schedule starting now at vehicle time `t0_s`.
    pub fn new(speed: Speed, t0_s: f64) -> Pacer {
        let now = Instant::now();
        let anchor = match speed {
            Speed::Factor(f) => now
                .checked_sub(Duration::from_secs_f64(t0_s.max(0.0) / f))
                .unwrap_or(now),
            Speed::Max => now,
        };
        Pacer {
            speed,
            anchor,
            late_steps: 0,
            lateness: Histogram::default(),
            interval_error: Histogram::default(),
            previous_late: None,
        }
    }

    /// The speed.
    pub fn speed(&self) -> Speed {
        self.speed
    }

    /// When vehicle time `t_s` is due, or `None` at `max` speed.
    /// Re-anchors (and counts a late step) when that is already far past.
    pub fn deadline(&mut self, t_s: f64) -> Option<Instant> {
        let Speed::Factor(f) = self.speed else { return None };
        let due = self.anchor + Duration::from_secs_f64(t_s.max(0.0) / f);
        let now = Instant::now();
        if now > due + Self::MAX_LAG {
            self.late_steps += 1;
            self.anchor += now - due;
            return Some(now);
        }
        Some(due)
    }

    /// Record that the wait for `deadline` ended now.
    pub fn woke(&mut self, deadline: Instant) {
        let late = Instant::now().saturating_duration_since(deadline);
        if let Some(previous) = self.previous_late {
            self.interval_error.add(late.abs_diff(previous));
        }
        self.previous_late = Some(late);
        self.lateness.add(late);
    }

    /// How late the wake-ups were.
    pub fn lateness(&self) -> &Histogram {
        &self.lateness
    }

    /// Error of the interval between consecutive wake-ups.
    pub fn interval_error(&self) -> &Histogram {
        &self.interval_error
    }

    /// Steps that started more than [`Pacer::MAX_LAG`] late.
    pub fn late_steps(&self) -> u64 {
        self.late_steps
    }
}

/// Precise waits: tokio's timer (1 ms resolution) until shortly before the
/// deadline, then a short blocking sleep on the kernel's high-resolution
/// timer for the rest (at most [`Ticker::FINE`]). Only the server's own
/// runtime thread is ever blocked, only for that last stretch, and every wait
/// yields to the runtime at least once (so the socket is serviced even when
/// the control period is shorter than the fine stretch).
#[derive(Debug, Default)]
pub struct Ticker;

impl Ticker {
    /// The stretch slept precisely (blocking).
    pub const FINE: Duration = Duration::from_micros(2500);

    /// A ticker.
    pub fn new() -> std::io::Result<Ticker> {
        Ok(Ticker)
    }

    /// Wait until `deadline`.
    pub async fn sleep_until(&self, deadline: Instant) {
        match deadline.checked_sub(Self::FINE) {
            Some(coarse) if coarse > Instant::now() => tokio::time::sleep_until(coarse).await,
            // Always let the other tasks (the socket's receiver) run once per wait.
            _ => tokio::task::yield_now().await,
        }
        let now = Instant::now();
        if deadline > now {
            std::thread::sleep(deadline - now);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_speeds() {
        assert_eq!("1".parse::<Speed>().unwrap(), Speed::Factor(1.0));
        assert_eq!("2.5".parse::<Speed>().unwrap(), Speed::Factor(2.5));
        assert_eq!("MAX".parse::<Speed>().unwrap(), Speed::Max);
        for bad in ["0", "-1", "nan", "inf", "fast", ""] {
            assert!(bad.parse::<Speed>().is_err(), "{bad}");
        }
    }

    #[test]
    fn deadlines_follow_vehicle_time_and_reanchor_when_late() {
        let mut p = Pacer::new(Speed::Factor(2.0), 0.0);
        let t0 = p.deadline(0.0).unwrap();
        assert_eq!(p.deadline(1.0).unwrap() - t0, Duration::from_millis(500));
        let mut fast = Pacer::new(Speed::Factor(1000.0), 0.0);
        std::thread::sleep(Duration::from_millis(150));
        // 1 ms of vehicle time was due 1 µs after the start: far past, so re-anchored to now.
        let d = fast.deadline(0.001).unwrap();
        assert_eq!(fast.late_steps(), 1);
        assert_eq!(fast.deadline(0.251).unwrap() - d, Duration::from_micros(250));
        assert!(Pacer::new(Speed::Max, 0.0).deadline(5.0).is_none());
    }

    #[test]
    fn histogram_quantiles() {
        let mut h = Histogram::default();
        assert_eq!(h.quantile(0.5), None);
        for us in 1..=100u64 {
            h.add(Duration::from_micros(us * 10));
        }
        assert_eq!(h.quantile(0.5), Some(Duration::from_micros(510)));
        assert_eq!(h.quantile(0.99), Some(Duration::from_micros(1000)));
        h.add(Duration::from_secs(1));
        assert_eq!(h.max(), Duration::from_secs(1));
        assert_eq!(h.count(), 101);
    }

    #[tokio::test]
    async fn ticker_wakes_at_the_deadline() {
        let ticker = Ticker::new().unwrap();
        let start = Instant::now();
        for k in 1..=5u32 {
            ticker.sleep_until(start + Duration::from_millis(3) * k).await;
            assert!(Instant::now() >= start + Duration::from_millis(3) * k);
        }
        assert!(start.elapsed() < Duration::from_millis(500));
    }
}
