//! Actuator override: an external controller (the PropGuard daemon) drives
//! the motors with SET_ACTUATOR_CONTROL_TARGET, group 0, `controls[0..4]` =
//! normalized thrust of M1..M4 in [0, 1].
//!
//! Promises (pure state machine on vehicle time, no I/O):
//! - an override is accepted only while armed and not crashed; a message
//!   with NaN or infinity in `controls[0..4]` is rejected whole (and
//!   counted), never partly applied; finite values outside [0, 1] are
//!   clamped;
//! - while the last accepted override is at most `timeout_s` old (vehicle
//!   time), the motors follow it — the override replaces only the flight
//!   controller's command, the motors' lag and limits still apply;
//! - once it is older, the flight controller takes the motors back, and
//!   [`ActuatorOverride::poll`] reports that once ([`Transition::TimedOut`]);
//! - `controls[4..8]`, `time_usec` and groups other than 0 carry nothing for
//!   a quadrotor: other groups are ignored (and counted).

use propguard_core::motors::MOTOR_COUNT;

/// Why an override message was not applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum OverrideRejection {
    /// A control of M1..M4 was NaN or infinite.
    #[error("non-finite control")]
    NonFinite,
    /// The vehicle is disarmed (or crashed).
    #[error("vehicle not armed")]
    NotArmed,
    /// Control group other than 0.
    #[error("control group {0} is not motor thrust")]
    Group(u8),
}

/// A change of who commands the motors.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Transition {
    /// The first accepted override after the flight controller had the motors.
    Started,
    /// No override for longer than the timeout: the flight controller has the motors.
    TimedOut {
        /// Age of the last override when it was noticed (s).
        age_s: f64,
    },
}

/// Counters for the summary.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct OverrideCounts {
    /// Messages applied.
    pub accepted: u64,
    /// Rejected for NaN/inf.
    pub rejected_non_finite: u64,
    /// Rejected because the vehicle was not armed.
    pub rejected_not_armed: u64,
    /// Ignored: another control group.
    pub ignored_group: u64,
    /// Values clamped into [0, 1] (per message).
    pub clamped: u64,
    /// Times the flight controller took the motors back after a timeout.
    pub timeouts: u64,
}

/// The override state.
#[derive(Debug, Clone)]
pub struct ActuatorOverride {
    timeout_s: f64,
    last: Option<(f64, [f64; MOTOR_COUNT])>,
    active: bool,
    counts: OverrideCounts,
    gaps: Vec<[f64; 2]>,
}

/// A pause between two accepted overrides longer than this (s) is kept in
/// [`ActuatorOverride::gaps`]: more than two missed 100 Hz commands.
pub const GAP_KEPT_S: f64 = 0.025;

/// At most this many gaps are kept.
const MAX_GAPS: usize = 1000;

impl ActuatorOverride {
    /// No override yet; overrides expire after `timeout_s`.
    pub fn new(timeout_s: f64) -> ActuatorOverride {
        ActuatorOverride {
            timeout_s,
            last: None,
            active: false,
            counts: OverrideCounts::default(),
            gaps: Vec::new(),
        }
    }

    /// The timeout (s).
    pub fn timeout_s(&self) -> f64 {
        self.timeout_s
    }

    /// Offer one SET_ACTUATOR_CONTROL_TARGET received at vehicle time `now_s`.
    /// Returns [`Transition::Started`] when this override takes the motors.
    pub fn offer(
        &mut self,
        now_s: f64,
        group: u8,
        controls: &[f32; 8],
        armed: bool,
    ) -> Result<Option<Transition>, OverrideRejection> {
        if group != 0 {
            self.counts.ignored_group += 1;
            return Err(OverrideRejection::Group(group));
        }
        if controls[..MOTOR_COUNT].iter().any(|c| !c.is_finite()) {
            self.counts.rejected_non_finite += 1;
            return Err(OverrideRejection::NonFinite);
        }
        if !armed {
            self.counts.rejected_not_armed += 1;
            return Err(OverrideRejection::NotArmed);
        }
        let raw: [f64; MOTOR_COUNT] = std::array::from_fn(|i| f64::from(controls[i]));
        let clamped = raw.map(|c| c.clamp(0.0, 1.0));
        if clamped != raw {
            self.counts.clamped += 1;
        }
        self.counts.accepted += 1;
        if let Some((t, _)) = self.last {
            if now_s - t > GAP_KEPT_S && self.gaps.len() < MAX_GAPS {
                self.gaps.push([t, now_s - t]);
            }
        }
        self.last = Some((now_s, clamped));
        let started = !self.active;
        self.active = true;
        Ok(started.then_some(Transition::Started))
    }

    /// The command in force at `now_s` (`None` = the flight controller's), and
    /// a timeout transition if the override just expired.
    pub fn poll(&mut self, now_s: f64) -> (Option<[f64; MOTOR_COUNT]>, Option<Transition>) {
        match self.last {
            Some((t, command)) if self.active => {
                let age_s = now_s - t;
                if age_s <= self.timeout_s + 1e-9 {
                    (Some(command), None)
                } else {
                    self.active = false;
                    self.counts.timeouts += 1;
                    (None, Some(Transition::TimedOut { age_s }))
                }
            }
            _ => (None, None),
        }
    }

    /// Drop any override at once (disarm, crash).
    pub fn cancel(&mut self) {
        self.active = false;
        self.last = None;
    }

    /// Whether an override has the motors.
    pub fn active(&self) -> bool {
        self.active
    }

    /// Counters.
    pub fn counts(&self) -> OverrideCounts {
        self.counts
    }

    /// Each pause longer than [`GAP_KEPT_S`] between two accepted overrides
    /// (vehicle time of the last override before it, its length; s): a
    /// daemon that died and came back shows here how long it was gone.
    pub fn gaps(&self) -> &[[f64; 2]] {
        &self.gaps
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn controls(v: [f32; 4]) -> [f32; 8] {
        [v[0], v[1], v[2], v[3], 0.0, 0.0, 0.0, 0.0]
    }

    #[test]
    fn follows_then_times_out() {
        let mut o = ActuatorOverride::new(0.1);
        assert_eq!(o.poll(0.0), (None, None));
        assert_eq!(
            o.offer(1.0, 0, &controls([0.5, 0.5, 0.5, 0.5]), true),
            Ok(Some(Transition::Started))
        );
        assert_eq!(
            o.offer(1.01, 0, &controls([0.25, 1.5, -1.0, 0.5]), true),
            Ok(None)
        );
        assert_eq!(o.poll(1.05).0, Some([0.25, 1.0, 0.0, 0.5]));
        assert_eq!(o.poll(1.11).0, Some([0.25, 1.0, 0.0, 0.5]));
        let (cmd, t) = o.poll(1.12);
        assert_eq!(cmd, None);
        assert!(matches!(t, Some(Transition::TimedOut { age_s }) if (age_s - 0.11).abs() < 1e-9));
        assert_eq!(o.poll(1.2), (None, None));
        let c = o.counts();
        assert_eq!((c.accepted, c.clamped, c.timeouts), (2, 1, 1));
    }

    #[test]
    fn keeps_each_pause_longer_than_two_missed_commands() {
        let mut o = ActuatorOverride::new(0.1);
        let c = controls([0.5; 4]);
        for t in [1.0, 1.01, 1.02, 1.18, 1.19, 1.22] {
            o.offer(t, 0, &c, true).unwrap();
        }
        let gaps = o.gaps();
        assert_eq!(gaps.len(), 2, "{gaps:?}");
        assert!(
            (gaps[0][0] - 1.02).abs() < 1e-9 && (gaps[0][1] - 0.16).abs() < 1e-9,
            "{gaps:?}"
        );
        assert!((gaps[1][1] - 0.03).abs() < 1e-9, "{gaps:?}");
    }

    #[test]
    fn rejects_nan_disarmed_and_other_groups() {
        let mut o = ActuatorOverride::new(0.1);
        assert_eq!(
            o.offer(0.0, 0, &controls([0.5, f32::NAN, 0.5, 0.5]), true),
            Err(OverrideRejection::NonFinite)
        );
        assert_eq!(
            o.offer(0.0, 0, &controls([0.5, f32::INFINITY, 0.5, 0.5]), true),
            Err(OverrideRejection::NonFinite)
        );
        assert_eq!(
            o.offer(0.0, 0, &controls([0.5; 4]), false),
            Err(OverrideRejection::NotArmed)
        );
        assert_eq!(
            o.offer(0.0, 1, &controls([0.5; 4]), true),
            Err(OverrideRejection::Group(1))
        );
        assert_eq!(o.poll(0.0), (None, None));
        let c = o.counts();
        assert_eq!(
            (
                c.rejected_non_finite,
                c.rejected_not_armed,
                c.ignored_group,
                c.accepted
            ),
            (2, 1, 1, 0)
        );
    }
}
