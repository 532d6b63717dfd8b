//! Time alignment of the motor-command and gyro streams on vehicle time.
//!
//! The autopilot stamps each command with the time of the attitude it was
//! computed from (PX4's ACTUATOR_OUTPUT_STATUS `time_usec`, the SITL's
//! likewise); a command is taken to act from `stamp + command_delay` until the
//! next one does (zero-order hold). Gyro samples arrive with their own
//! stamps. A gyro interval `[t0, t1]` is evaluated only once the commands
//! acting over all of it are known — a command acting at or after `t1` has
//! arrived — or, when that command is late by more than `max_wait_s`, with
//! the last command held, if that command is still fresh
//! (`max_command_age_s`); otherwise the interval is skipped and counted.
//! Out-of-order, duplicate and non-finite samples are dropped and counted;
//! a gap longer than `max_interval_s` between gyro samples is skipped.
//! A lost command sample leaves a hole in the zero-order hold: the motors
//! did something the history does not know. A short hole — up to
//! `max_bridged_hole_s`, two lost samples at 100 Hz — is bridged: the
//! missing samples are taken on the line between their neighbours, at the
//! stream's own period (the shortest stamp step seen), and counted
//! (`samples_bridged`). An autopilot's commands are a smooth controller
//! output sampled at 100 Hz, so one interpolated 10 ms sample is off by
//! less than the thrust noise, while holding the old command for 20 ms is
//! not; and without bridging, 5 % loss left a third of the intervals
//! unjudged and once delayed a detection to 350 ms. A longer hole stays a
//! hole: [`CommandHistory::largest_hold_us`] finds it (longer than
//! `max_command_gap_s`), and the detector does not judge the intervals it
//! reaches (see [`super::residual`]).
//! Nothing assumes the two streams run at the same rate.
//!
//! A one-tick (10 ms) error in the assumed command delay costs about 100 ms
//! of detection latency (DESIGN.md): the delay is part of the identified
//! model ([`super::identify`]), and [`AlignmentReport`] says what was seen.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use super::verdict::VehicleTime;
use crate::motors::MOTOR_COUNT;

/// One gyro reading.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GyroSample {
    /// Vehicle time of the reading.
    pub t: VehicleTime,
    /// Body rate FRD (rad/s).
    pub rate_body_rad_s: [f64; 3],
}

/// The motor commands in force from `t` on, as reported.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CommandSample {
    /// Vehicle time stamp of the commands.
    pub t: VehicleTime,
    /// Normalized thrust commands M1..M4 in [0, 1] (clamped here; NaN is dropped).
    pub command: [f64; MOTOR_COUNT],
}

/// What the aligner saw (counts since construction or reset).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct AlignmentReport {
    /// Command delay assumed by the model (s): a command acts from stamp + this.
    pub command_delay_s: f64,
    /// Gyro intervals evaluated.
    pub intervals_evaluated: u64,
    /// Intervals evaluated with the last command held because the next was late.
    pub intervals_held: u64,
    /// Intervals skipped: gap longer than the limit.
    pub intervals_skipped_gap: u64,
    /// Intervals skipped: no fresh command covered them.
    pub intervals_skipped_stale: u64,
    /// Intervals not judged: a lost command sample left the motor state unknown.
    #[serde(default)]
    pub intervals_skipped_command_gap: u64,
    /// Samples dropped as out of order, duplicate or non-finite.
    pub samples_dropped: u64,
    /// Lost command samples bridged by interpolation.
    #[serde(default)]
    pub samples_bridged: u64,
    /// Mean gyro interval evaluated (s).
    pub interval_mean_s: f64,
    /// Standard deviation of the gyro interval (s): the stream's jitter.
    pub interval_jitter_s: f64,
    /// Longest gyro interval evaluated (s).
    pub interval_max_s: f64,
    /// Latest gyro stamp minus latest command stamp at the last update (s).
    pub skew_s: f64,
    /// Largest |skew| seen (s).
    pub max_abs_skew_s: f64,
    #[serde(skip)]
    interval_m2: f64,
}

impl AlignmentReport {
    fn record_interval(&mut self, h_s: f64) {
        self.intervals_evaluated += 1;
        let n = self.intervals_evaluated as f64;
        let delta = h_s - self.interval_mean_s;
        self.interval_mean_s += delta / n;
        self.interval_m2 += delta * (h_s - self.interval_mean_s);
        self.interval_jitter_s = (self.interval_m2 / n).max(0.0).sqrt();
        self.interval_max_s = self.interval_max_s.max(h_s);
    }
}

/// Limits of the alignment.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AlignConfig {
    /// Longest gyro interval evaluated (s); longer ones are gaps.
    pub max_interval_s: f64,
    /// How long past an interval's end to wait for the command acting at its end (s).
    pub max_wait_s: f64,
    /// Oldest a held command may be, relative to the interval's end (s).
    pub max_command_age_s: f64,
    /// Longest a command may act before the next one (s); a longer hold
    /// means a sample was lost.
    #[serde(default = "default_max_command_gap_s")]
    pub max_command_gap_s: f64,
    /// Longest hole between two command samples that is bridged by
    /// interpolation (s); 0 bridges nothing.
    #[serde(default = "default_max_bridged_hole_s")]
    pub max_bridged_hole_s: f64,
    /// The residual's standard deviation is multiplied by this on intervals
    /// a bridged command reaches (it is an estimate, not a report).
    #[serde(default = "default_bridged_std_scale")]
    pub bridged_std_scale: f64,
}

fn default_bridged_std_scale() -> f64 {
    AlignConfig::default().bridged_std_scale
}

fn default_max_command_gap_s() -> f64 {
    AlignConfig::default().max_command_gap_s
}

fn default_max_bridged_hole_s() -> f64 {
    AlignConfig::default().max_bridged_hole_s
}

impl Default for AlignConfig {
    /// 35 ms gaps, 25 ms wait, 25 ms command age, 15 ms command holds, 35 ms
    /// bridged holes weighed with 1.5x the residual std: for 100 Hz streams.
    /// The 1.5 was chosen on `eval detection --seed 3001` flights (10 h,
    /// 5 % and 20 % loss) against 1, 1.25 and 2.
    fn default() -> Self {
        AlignConfig {
            max_interval_s: 0.035,
            max_wait_s: 0.025,
            max_command_age_s: 0.025,
            max_command_gap_s: 0.015,
            max_bridged_hole_s: 0.035,
            bridged_std_scale: 1.5,
        }
    }
}

/// Capacity of the command history (samples): 0.3 s at 100 Hz, more than any wait.
const HISTORY: usize = 32;
/// Gyro samples that may wait for their commands.
const PENDING: usize = 8;

/// Recent commands in stamp order.
#[derive(Debug, Clone, Default)]
pub struct CommandHistory {
    buf: VecDeque<(i64, [f64; MOTOR_COUNT])>,
    /// Bridged holes: stamps of the samples either side.
    bridged: VecDeque<(i64, i64)>,
}

impl CommandHistory {
    /// Add a command; `None` (dropped) when out of order, a duplicate stamp,
    /// or non-finite. A hole of up to `bridge_us` before it, a whole number
    /// (≥ 2) of the stream's periods long, is first filled with samples on
    /// the line between its ends; returns how many.
    pub fn push(&mut self, c: &CommandSample, bridge_us: i64) -> Option<u32> {
        if c.command.iter().any(|v| !v.is_finite()) {
            return None;
        }
        let t = c.t.as_us() as i64;
        let command = c.command.map(|v| v.clamp(0.0, 1.0));
        let Some(&(last_t, last)) = self.buf.back() else {
            self.buf.push_back((t, command));
            return Some(0);
        };
        if last_t >= t {
            return None;
        }
        let hole = t - last_t;
        let mut bridged = 0;
        if hole <= bridge_us {
            if let Some(period) = self.period_us() {
                let n = (hole as f64 / period as f64).round() as i64;
                if n >= 2 && (hole - n * period).abs() * 4 <= period {
                    for j in 1..n {
                        let f = j as f64 / n as f64;
                        let at = last_t + (hole * j) / n;
                        self.append((at, std::array::from_fn(|m| last[m] + f * (command[m] - last[m]))));
                        bridged += 1;
                    }
                    let oldest = self.buf.front().map_or(last_t, |b| b.0);
                    while self.bridged.front().is_some_and(|h| h.1 < oldest) {
                        self.bridged.pop_front();
                    }
                    self.bridged.push_back((last_t, t));
                }
            }
        }
        self.append((t, command));
        Some(bridged)
    }

    fn append(&mut self, sample: (i64, [f64; MOTOR_COUNT])) {
        if self.buf.len() == HISTORY {
            self.buf.pop_front();
        }
        self.buf.push_back(sample);
    }

    /// The stream's period: the shortest stamp step in the history (losses
    /// only lengthen steps), once there are at least four steps.
    fn period_us(&self) -> Option<i64> {
        if self.buf.len() < 5 {
            return None;
        }
        let steps = self
            .buf
            .iter()
            .zip(self.buf.iter().skip(1))
            .map(|(a, b)| b.0 - a.0);
        steps.filter(|&d| d > 0).min()
    }

    /// Stamp of the newest command (µs).
    pub fn latest_us(&self) -> Option<i64> {
        self.buf.back().map(|(t, _)| *t)
    }

    /// Forget everything.
    pub fn clear(&mut self) {
        self.buf.clear();
        self.bridged.clear();
    }

    /// Whether a bridged command acts anywhere in `[from_us, to_us]`
    /// (acting time = stamp + `delay_us`).
    pub fn bridged_within(&self, from_us: i64, to_us: i64, delay_us: i64) -> bool {
        self.bridged
            .iter()
            .any(|&(a, b)| a + delay_us < to_us && b + delay_us > from_us)
    }

    /// Whether empty.
    pub fn is_empty(&self) -> bool {
        self.buf.is_empty()
    }

    /// The longest any command acted before the next over `[from_us, to_us]`
    /// (acting time = stamp + `delay_us`; the last one acts until `to_us`),
    /// or `None` when no command acts by `from_us`.
    pub fn largest_hold_us(&self, from_us: i64, to_us: i64, delay_us: i64) -> Option<i64> {
        let first = self.acting_at(from_us, delay_us)?;
        if self.buf[first].0 + delay_us > from_us {
            return None;
        }
        let mut largest = 0;
        for i in first..self.buf.len() {
            let start = self.buf[i].0 + delay_us;
            if start > to_us {
                break;
            }
            let end = self
                .buf
                .get(i + 1)
                .map_or(to_us, |(t, _)| (t + delay_us).min(to_us));
            largest = largest.max(end - start);
        }
        Some(largest)
    }

    /// Index of the command acting at `t_us` given `delay_us` (the last with
    /// stamp + delay ≤ t); the oldest when all act later.
    fn acting_at(&self, t_us: i64, delay_us: i64) -> Option<usize> {
        if self.buf.is_empty() {
            return None;
        }
        let mut i = self.buf.len() - 1;
        while i > 0 && self.buf[i].0 + delay_us > t_us {
            i -= 1;
        }
        Some(i)
    }
}

/// First-order motor lag state: the thrust each motor makes (N, before any
/// loss), propagated exactly through the zero-order-hold commands.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MotorLag {
    /// Thrust per motor (N).
    pub thrust_n: [f64; MOTOR_COUNT],
    /// Time the state refers to (µs); `None` before the first command.
    pub t_us: Option<i64>,
}

impl MotorLag {
    /// Advance to `until_us`; returns the mean thrust per motor over the step
    /// (N). Starts at the steady state of the first command it sees.
    pub fn advance(
        &mut self,
        history: &CommandHistory,
        until_us: i64,
        delay_us: i64,
        time_constant_s: f64,
        max_thrust_n: f64,
    ) -> [f64; MOTOR_COUNT] {
        let Some(mut i) = history.acting_at(self.t_us.unwrap_or(until_us), delay_us) else {
            return self.thrust_n;
        };
        let mut cursor = match self.t_us {
            Some(t) => t,
            None => {
                self.thrust_n = history.buf[i].1.map(|c| c * max_thrust_n);
                self.t_us = Some(until_us);
                return self.thrust_n;
            }
        };
        if until_us <= cursor {
            return self.thrust_n;
        }
        let start = cursor;
        let mut integral = [0.0; MOTOR_COUNT];
        while cursor < until_us {
            let next = history.buf.get(i + 1).map_or(i64::MAX, |(t, _)| t + delay_us);
            let end = next.min(until_us);
            if end > cursor {
                let h = (end - cursor) as f64 * 1e-6;
                let decay = (-h / time_constant_s).exp();
                let w = time_constant_s * (1.0 - decay);
                let cmd = &history.buf[i].1;
                for m in 0..MOTOR_COUNT {
                    let u = cmd[m] * max_thrust_n;
                    let d = self.thrust_n[m] - u;
                    integral[m] += u * h + d * w;
                    self.thrust_n[m] = u + d * decay;
                }
                cursor = end;
            }
            if next <= until_us {
                i += 1;
            }
        }
        self.t_us = Some(until_us);
        let span = (until_us - start) as f64 * 1e-6;
        integral.map(|v| v / span)
    }
}

/// A gyro interval ready to evaluate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Interval {
    /// Start (µs).
    pub t0_us: i64,
    /// End (µs).
    pub t1_us: i64,
    /// Body rate at the start (rad/s).
    pub rate0: [f64; 3],
    /// Body rate at the end (rad/s).
    pub rate1: [f64; 3],
}

impl Interval {
    /// Length (s).
    pub fn dt_s(&self) -> f64 {
        (self.t1_us - self.t0_us) as f64 * 1e-6
    }

    /// Measured angular acceleration over the interval (rad/s²).
    pub fn accel_rad_s2(&self) -> [f64; 3] {
        let h = self.dt_s();
        std::array::from_fn(|a| (self.rate1[a] - self.rate0[a]) / h)
    }

    /// Mean body rate (rad/s).
    pub fn mean_rate(&self) -> [f64; 3] {
        std::array::from_fn(|a| 0.5 * (self.rate0[a] + self.rate1[a]))
    }
}

/// Why the oldest pending interval cannot be evaluated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Skip {
    /// Longer than `max_interval_s`.
    Gap,
    /// No fresh command covers it.
    Stale,
}

/// Pairs consecutive gyro samples into intervals once their commands are known.
#[derive(Debug, Clone)]
pub struct Aligner {
    config: AlignConfig,
    /// Commands received.
    pub history: CommandHistory,
    last_gyro: Option<GyroSample>,
    pending: VecDeque<GyroSample>,
    report: AlignmentReport,
    latest_gyro_us: Option<i64>,
}

impl Aligner {
    /// An empty aligner.
    pub fn new(config: AlignConfig, command_delay_s: f64) -> Aligner {
        let report = AlignmentReport {
            command_delay_s,
            ..AlignmentReport::default()
        };
        Aligner {
            config,
            history: CommandHistory::default(),
            last_gyro: None,
            pending: VecDeque::with_capacity(PENDING),
            report,
            latest_gyro_us: None,
        }
    }

    /// The report so far.
    pub fn report(&self) -> &AlignmentReport {
        &self.report
    }

    /// How much less an interval over `[from_us, to_us]` weighs: the
    /// residual std's multiplier, `bridged_std_scale` where a bridged
    /// command acts, else 1.
    pub fn std_scale(&self, from_us: i64, to_us: i64, delay_us: i64) -> f64 {
        if self.history.bridged_within(from_us, to_us, delay_us) {
            self.config.bridged_std_scale
        } else {
            1.0
        }
    }

    /// Whether the commands acting over `[from_us, to_us]` are all known: no
    /// hold longer than `max_command_gap_s` (a lost sample). When not, the
    /// caller skips the interval and it is counted here.
    pub fn commands_known(&mut self, from_us: i64, to_us: i64, delay_us: i64) -> bool {
        let limit_us = (self.config.max_command_gap_s * 1e6).round() as i64;
        let known = self
            .history
            .largest_hold_us(from_us, to_us, delay_us)
            .is_some_and(|h| h <= limit_us);
        if !known {
            self.report.intervals_skipped_command_gap += 1;
        }
        known
    }

    /// Take this tick's samples.
    pub fn push(&mut self, gyro: Option<&GyroSample>, command: Option<&CommandSample>) {
        if let Some(c) = command {
            let bridge_us = (self.config.max_bridged_hole_s * 1e6).round() as i64;
            match self.history.push(c, bridge_us) {
                Some(bridged) => self.report.samples_bridged += u64::from(bridged),
                None => self.report.samples_dropped += 1,
            }
        }
        if let Some(g) = gyro {
            let t = g.t.as_us() as i64;
            let newer = self.latest_gyro_us.is_none_or(|last| t > last);
            if newer && g.rate_body_rad_s.iter().all(|v| v.is_finite()) {
                if self.pending.len() == PENDING {
                    // Commands stopped: the oldest waiting sample becomes the new start.
                    self.last_gyro = self.pending.pop_front();
                    self.report.intervals_skipped_stale += 1;
                }
                self.pending.push_back(*g);
                self.latest_gyro_us = Some(t);
            } else {
                self.report.samples_dropped += 1;
            }
        }
        if let (Some(g), Some(c)) = (self.latest_gyro_us, self.history.latest_us()) {
            let skew = (g - c) as f64 * 1e-6;
            self.report.skew_s = skew;
            self.report.max_abs_skew_s = self.report.max_abs_skew_s.max(skew.abs());
        }
    }

    /// The next interval to evaluate at vehicle time `now_us`, with the command
    /// delay `delay_us`: `Ok(Some)` ready, `Ok(None)` nothing ready (waiting),
    /// `Err(skip)` the oldest interval was dropped (call again).
    pub fn next(&mut self, now_us: i64, delay_us: i64) -> Result<Option<Interval>, Skip> {
        let Some(next) = self.pending.front().copied() else {
            return Ok(None);
        };
        let Some(prev) = self.last_gyro else {
            self.last_gyro = self.pending.pop_front();
            return Ok(None);
        };
        let t0 = prev.t.as_us() as i64;
        let t1 = next.t.as_us() as i64;
        let h = (t1 - t0) as f64 * 1e-6;
        if h > self.config.max_interval_s {
            self.last_gyro = self.pending.pop_front();
            self.report.intervals_skipped_gap += 1;
            return Err(Skip::Gap);
        }
        let covered = self.history.latest_us().map(|c| c + delay_us);
        let ready = covered.is_some_and(|c| c >= t1);
        if !ready {
            let waited = (now_us - t1) as f64 * 1e-6;
            if waited < self.config.max_wait_s {
                return Ok(None);
            }
            let fresh = covered.is_some_and(|c| (t1 - c) as f64 * 1e-6 <= self.config.max_command_age_s);
            if !fresh {
                self.last_gyro = self.pending.pop_front();
                self.report.intervals_skipped_stale += 1;
                return Err(Skip::Stale);
            }
            self.report.intervals_held += 1;
        }
        self.last_gyro = self.pending.pop_front();
        self.report.record_interval(h);
        Ok(Some(Interval {
            t0_us: t0,
            t1_us: t1,
            rate0: prev.rate_body_rad_s,
            rate1: next.rate_body_rad_s,
        }))
    }

    /// The command delay the model assumes from now on (reported only: the
    /// delay is an argument of [`Aligner::next`]).
    pub fn set_command_delay(&mut self, command_delay_s: f64) {
        self.report.command_delay_s = command_delay_s;
    }

    /// Forget the gyro samples (keep commands): after the ground or a gap.
    pub fn restart_gyro(&mut self) {
        self.last_gyro = None;
        self.pending.clear();
    }

    /// Forget everything and the report's counts.
    pub fn reset(&mut self) {
        let delay = self.report.command_delay_s;
        *self = Aligner::new(self.config, delay);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cmd(ms: u64, c: f64) -> CommandSample {
        CommandSample {
            t: VehicleTime::from_ms(ms),
            command: [c; 4],
        }
    }

    fn gyro(ms: u64) -> GyroSample {
        GyroSample {
            t: VehicleTime::from_ms(ms),
            rate_body_rad_s: [0.0; 3],
        }
    }

    #[test]
    fn motor_lag_mean_matches_the_closed_form() {
        let mut h = CommandHistory::default();
        h.push(&cmd(0, 0.0), 0);
        h.push(&cmd(10, 1.0), 0);
        let mut lag = MotorLag::default();
        lag.advance(&h, 0, 0, 0.03, 4.0);
        lag.advance(&h, 10_000, 0, 0.03, 4.0);
        assert_eq!(lag.thrust_n, [0.0; 4]);
        let mean = lag.advance(&h, 20_000, 0, 0.03, 4.0);
        let tau = 0.03;
        let expect = 4.0 * (1.0 - tau / 0.01 * (1.0 - (-0.01f64 / tau).exp()));
        assert!((mean[0] - expect).abs() < 1e-12, "{} vs {expect}", mean[0]);
        let end = 4.0 * (1.0 - (-0.01f64 / tau).exp());
        assert!((lag.thrust_n[0] - end).abs() < 1e-12);
    }

    #[test]
    fn a_delay_shifts_the_command_in_time() {
        let mut h = CommandHistory::default();
        h.push(&cmd(0, 0.0), 0);
        h.push(&cmd(10, 1.0), 0);
        let mut lag = MotorLag::default();
        lag.advance(&h, 0, 5_000, 0.03, 4.0);
        lag.advance(&h, 10_000, 5_000, 0.03, 4.0);
        // With 5 ms delay the step acts over the last half of [10, 20] ms only.
        let mean = lag.advance(&h, 20_000, 5_000, 0.03, 4.0);
        let tau = 0.03;
        let expect = 4.0 * 0.5 * (1.0 - tau / 0.005 * (1.0 - (-0.005f64 / tau).exp()));
        assert!((mean[0] - expect).abs() < 1e-12);
    }

    #[test]
    fn intervals_wait_for_their_commands_and_skip_gaps() {
        let mut a = Aligner::new(AlignConfig::default(), 0.0);
        a.push(Some(&gyro(0)), Some(&cmd(0, 0.5)));
        assert_eq!(a.next(0, 0), Ok(None));
        // Gyro at 10 ms arrives before the command stamped 10 ms.
        a.push(Some(&gyro(10)), None);
        assert_eq!(a.next(10_000, 0), Ok(None));
        a.push(None, Some(&cmd(10, 0.5)));
        let i = a.next(10_000, 0).unwrap().unwrap();
        assert_eq!((i.t0_us, i.t1_us), (0, 10_000));
        // A 50 ms gap is skipped.
        a.push(Some(&gyro(60)), Some(&cmd(60, 0.5)));
        assert_eq!(a.next(60_000, 0), Err(Skip::Gap));
        assert_eq!(a.report().intervals_skipped_gap, 1);
        // Out of order and duplicate samples are dropped.
        a.push(Some(&gyro(55)), Some(&cmd(60, 0.5)));
        assert_eq!(a.report().samples_dropped, 2);
    }

    #[test]
    fn a_short_hole_is_bridged_on_the_line_and_a_long_one_is_left() {
        let mut h = CommandHistory::default();
        for ms in [0, 10, 20, 30, 40] {
            assert_eq!(h.push(&cmd(ms, 0.5), 35_000), Some(0));
        }
        // 50 lost: bridged at 0.6 between 0.5 and 0.7.
        assert_eq!(h.push(&cmd(60, 0.7), 35_000), Some(1));
        assert_eq!(h.largest_hold_us(40_000, 60_000, 0), Some(10_000));
        let mid = h.buf[h.acting_at(50_000, 0).unwrap()];
        assert_eq!(mid.0, 50_000);
        assert!((mid.1[0] - 0.6).abs() < 1e-12, "{mid:?}");
        // Two lost: bridged; three lost (40 ms) is more than 35 ms: a hole.
        assert_eq!(h.push(&cmd(90, 0.7), 35_000), Some(2));
        assert_eq!(h.push(&cmd(130, 0.7), 35_000), Some(0));
        assert_eq!(h.largest_hold_us(90_000, 130_000, 0), Some(40_000));
        // Not a whole number of periods (a stamp off the grid): not bridged.
        assert_eq!(h.push(&cmd(145, 0.7), 35_000), Some(0));
        // Bridging off.
        assert_eq!(h.push(&cmd(165, 0.7), 0), Some(0));
        assert_eq!(h.push(&cmd(165, 0.7), 35_000), None);
    }

    #[test]
    fn a_late_command_is_held_only_while_fresh() {
        let mut a = Aligner::new(AlignConfig::default(), 0.0);
        a.push(Some(&gyro(0)), Some(&cmd(0, 0.5)));
        a.next(0, 0).unwrap();
        a.push(Some(&gyro(10)), None);
        assert_eq!(a.next(20_000, 0), Ok(None));
        assert!(a.next(40_000, 0).unwrap().is_some());
        assert_eq!(a.report().intervals_held, 1);
        a.push(Some(&gyro(40)), None);
        assert_eq!(a.next(40_000, 0), Ok(None));
        // The newest command acts from 0 ms: 40 ms before the interval's end, too stale.
        assert_eq!(a.next(100_000, 0), Err(Skip::Stale));
        assert_eq!(a.report().intervals_skipped_stale, 1);
    }
}
