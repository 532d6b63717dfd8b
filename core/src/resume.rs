//! Resuming an engagement across a restart of the daemon.
//!
//! After a motor loss the vehicle lives only as long as the daemon flies
//! it: the autopilot cannot fly three motors. So the daemon records each
//! engagement ([`Engagement`]: the lost motors, the target, the state it
//! last flew) before its first command and while it flies, and a daemon
//! that starts and finds a fresh record hands it to
//! [`crate::supervisor::Supervisor::resume`]. At the first fresh state the
//! core checks that the telemetry still agrees with the record
//! ([`Engagement::check`]) and re-engages at once, or refuses with a
//! [`ResumeRefusal`].
//!
//! What is checked here is what only the vehicle's telemetry can say
//! (pure, on vehicle time): the autopilot did not reboot (its clock did not
//! go back), the record is not from long ago, the vehicle is still in the
//! air, and the evidence of the loss still holds: a vehicle flown on three
//! or two motors spins about its thrust axis (5–30 rad/s within a second
//! of the takeover, since the lost motor's drag torque is gone), which a
//! healthy vehicle under its autopilot never does and which the autopilot
//! cannot stop in the 100–200 ms of a restart. A recorded spin that has
//! stopped or reversed means the record no longer describes this vehicle.
//! The file (format, which autopilot, wall-clock age) is the daemon's to
//! check; [`SavedEngagement`] is its contents.

use serde::{Deserialize, Serialize};

use crate::detect::VehicleTime;
use crate::motors::{Motor, MotorHealth};
use crate::state::VehicleState;

/// Yaw rate (rad/s) from which a recorded spin is evidence of the loss
/// that must still be seen at the resume.
pub const SPIN_EVIDENCE_RAD_S: f64 = 2.0;

/// Share of a recorded spin (same sign) that must still be there.
pub const SPIN_KEPT_SHARE: f64 = 0.5;

/// Longest vehicle time from the record to the resume (s): a daemon gone
/// longer than this has lost the vehicle, or the record is another flight's.
pub const MAX_RESUME_GAP_S: f64 = 5.0;

/// One engagement as the core flies it, enough to fly on after a restart.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Engagement {
    /// The motors flown (the others are lost).
    pub health: MotorHealth,
    /// The first motor lost (it set the detector's 3→2 stage).
    pub first_failed: Motor,
    /// The position target held (NED m) and since when.
    pub target_ned_m: [f64; 3],
    /// Vehicle time the target was set.
    pub target_since: VehicleTime,
    /// Vehicle time of the state below.
    pub t: VehicleTime,
    /// Body rates then (rad/s): the spin is the evidence of the loss.
    pub rate_body_rad_s: [f64; 3],
    /// Position then (NED m).
    pub position_ned_m: [f64; 3],
}

/// Why a recorded engagement was not resumed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ResumeRefusal {
    /// The autopilot's clock is behind the record: it rebooted.
    #[error("the autopilot's clock went back from {recorded_s:.3} s to {now_s:.3} s: it rebooted")]
    Rebooted {
        /// Vehicle time of the record (s).
        recorded_s: f64,
        /// Vehicle time now (s).
        now_s: f64,
    },
    /// Too much vehicle time since the record.
    #[error("recorded {gap_s:.2} s of vehicle time ago (at most {MAX_RESUME_GAP_S} s)")]
    Stale {
        /// Vehicle time since the record (s).
        gap_s: f64,
    },
    /// The vehicle is on the ground.
    #[error("the vehicle is on the ground (height {height_m:.2} m)")]
    OnGround {
        /// Height above the take-off point (m).
        height_m: f64,
    },
    /// The recorded spin stopped or reversed.
    #[error(
        "yaw rate {now_rad_s:.1} rad/s, recorded {recorded_rad_s:.1} rad/s: the loss it showed is not seen"
    )]
    SpinGone {
        /// Recorded (rad/s).
        recorded_rad_s: f64,
        /// Now (rad/s).
        now_rad_s: f64,
    },
    /// The record's motors make no case to fly.
    #[error("health {0} records no lost motor")]
    NoLoss(MotorHealth),
    /// The daemon is configured never to engage.
    #[error("supervisor.engage = never")]
    EngageNever,
}

impl Engagement {
    /// Whether the state at the resume agrees with the record.
    pub fn check(&self, state: &VehicleState, airborne: bool) -> Result<(), ResumeRefusal> {
        if self.health == MotorHealth::ALL_WORKING {
            return Err(ResumeRefusal::NoLoss(self.health));
        }
        if state.t < self.t {
            return Err(ResumeRefusal::Rebooted {
                recorded_s: self.t.as_secs_f64(),
                now_s: state.t.as_secs_f64(),
            });
        }
        let gap_s = state.t.secs_since(self.t);
        if gap_s > MAX_RESUME_GAP_S {
            return Err(ResumeRefusal::Stale { gap_s });
        }
        if !airborne {
            return Err(ResumeRefusal::OnGround {
                height_m: -state.position_ned_m.z,
            });
        }
        let recorded = self.rate_body_rad_s[2];
        let now = state.rate_body_rad_s.z;
        if recorded.abs() >= SPIN_EVIDENCE_RAD_S && now * recorded.signum() < SPIN_KEPT_SHARE * recorded.abs()
        {
            return Err(ResumeRefusal::SpinGone {
                recorded_rad_s: recorded,
                now_rad_s: now,
            });
        }
        Ok(())
    }
}

/// The format tag of [`SavedEngagement`].
pub const SAVED_ENGAGEMENT_FORMAT: &str = "propguard-engagement-v1";

/// The engagement file: the record, and what it belongs to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SavedEngagement {
    /// Format tag.
    pub format: String,
    /// The airframe flown.
    pub airframe: String,
    /// The autopilot (MAVLink system and component id).
    pub autopilot_ids: [u8; 2],
    /// Its kind as the daemon names it (`px4`, `ardupilot`), if known.
    pub autopilot: Option<String>,
    /// ArduPilot's motor curve as read from its parameters (PWM min, PWM
    /// max, spin min, spin max, expo), so a restart commands at once.
    pub motor_curve: Option<[f64; 5]>,
    /// Wall time of the write (ms since the Unix epoch).
    pub written_unix_ms: u64,
    /// Working motors (bit i = M(i+1)).
    pub health_mask: u8,
    /// The first motor lost (1..4).
    pub first_failed: u8,
    /// Target held (NED m).
    pub target_ned_m: [f64; 3],
    /// Vehicle time the target was set (µs).
    pub target_since_us: u64,
    /// Vehicle time of the record (µs).
    pub t_us: u64,
    /// Body rates then (rad/s).
    pub rate_body_rad_s: [f64; 3],
    /// Position then (NED m).
    pub position_ned_m: [f64; 3],
}

/// Why an engagement file is not used.
#[derive(Debug, thiserror::Error)]
pub enum SavedEngagementError {
    /// Not JSON of the format.
    #[error("not a PropGuard engagement record: {0}")]
    Parse(#[from] serde_json::Error),
    /// Another format version.
    #[error("format `{0}`, expected `{SAVED_ENGAGEMENT_FORMAT}`")]
    Format(String),
    /// A field out of range.
    #[error("bad record: {0}")]
    Bad(String),
}

impl SavedEngagement {
    /// The record of `e`, written at wall time `written_unix_ms`.
    pub fn new(
        e: &Engagement,
        airframe: &str,
        autopilot_ids: [u8; 2],
        written_unix_ms: u64,
    ) -> SavedEngagement {
        SavedEngagement {
            format: SAVED_ENGAGEMENT_FORMAT.into(),
            airframe: airframe.into(),
            autopilot_ids,
            autopilot: None,
            motor_curve: None,
            written_unix_ms,
            health_mask: e.health.mask(),
            first_failed: e.first_failed.number(),
            target_ned_m: e.target_ned_m,
            target_since_us: e.target_since.as_us(),
            t_us: e.t.as_us(),
            rate_body_rad_s: e.rate_body_rad_s,
            position_ned_m: e.position_ned_m,
        }
    }

    /// The file's JSON (one line).
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).unwrap_or_default()
    }

    /// Read `text`: the format, and every field in range.
    pub fn parse(text: &str) -> Result<SavedEngagement, SavedEngagementError> {
        let saved: SavedEngagement = serde_json::from_str(text)?;
        if saved.format != SAVED_ENGAGEMENT_FORMAT {
            return Err(SavedEngagementError::Format(saved.format));
        }
        saved.engagement()?;
        Ok(saved)
    }

    /// The engagement it records.
    pub fn engagement(&self) -> Result<Engagement, SavedEngagementError> {
        let bad = |what: String| SavedEngagementError::Bad(what);
        let health = MotorHealth::from_mask(self.health_mask)
            .ok_or_else(|| bad(format!("health_mask {}", self.health_mask)))?;
        let first_failed = Motor::from_number(self.first_failed)
            .ok_or_else(|| bad(format!("first_failed {}", self.first_failed)))?;
        if health.is_working(first_failed) {
            return Err(bad(format!(
                "first_failed M{} is working in {health}",
                self.first_failed
            )));
        }
        let finite = self
            .target_ned_m
            .iter()
            .chain(&self.rate_body_rad_s)
            .chain(&self.position_ned_m)
            .all(|v| v.is_finite());
        if !finite {
            return Err(bad("a non-finite number".into()));
        }
        if self.target_since_us > self.t_us {
            return Err(bad("target set after the record".into()));
        }
        Ok(Engagement {
            health,
            first_failed,
            target_ned_m: self.target_ned_m,
            target_since: VehicleTime(self.target_since_us),
            t: VehicleTime(self.t_us),
            rate_body_rad_s: self.rate_body_rad_s,
            position_ned_m: self.position_ned_m,
        })
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::{Matrix3, Vector3};

    use super::*;

    fn engagement(yaw_rate_rad_s: f64) -> Engagement {
        Engagement {
            health: MotorHealth::ALL_WORKING.with_failed(Motor::M2),
            first_failed: Motor::M2,
            target_ned_m: [0.0, 0.0, -5.0],
            target_since: VehicleTime::from_secs_f64(10.0),
            t: VehicleTime::from_secs_f64(12.0),
            rate_body_rad_s: [0.1, -0.2, yaw_rate_rad_s],
            position_ned_m: [0.1, 0.0, -5.0],
        }
    }

    fn state(t_s: f64, height_m: f64, yaw_rate_rad_s: f64) -> VehicleState {
        VehicleState {
            t: VehicleTime::from_secs_f64(t_s),
            r_body_to_world: Matrix3::identity(),
            q_wxyz: [1.0, 0.0, 0.0, 0.0],
            rate_body_rad_s: Vector3::new(0.0, 0.0, yaw_rate_rad_s),
            position_ned_m: Vector3::new(0.0, 0.0, -height_m),
            velocity_ned_m_s: Vector3::zeros(),
        }
    }

    #[test]
    fn a_record_the_telemetry_agrees_with_is_resumed() {
        let e = engagement(-10.0);
        assert_eq!(e.check(&state(12.15, 4.8, -9.0), true), Ok(()));
        // A spin not yet built up (killed right after the takeover) is no evidence either way.
        assert_eq!(engagement(-1.0).check(&state(12.15, 4.8, 0.2), true), Ok(()));
    }

    #[test]
    fn a_record_the_telemetry_contradicts_is_refused() {
        let e = engagement(-10.0);
        let refused = |s: VehicleState, airborne: bool| e.check(&s, airborne).unwrap_err();
        assert!(matches!(
            refused(state(3.0, 4.8, -9.0), true),
            ResumeRefusal::Rebooted { .. }
        ));
        assert!(matches!(
            refused(state(17.5, 4.8, -9.0), true),
            ResumeRefusal::Stale { .. }
        ));
        assert!(matches!(
            refused(state(12.2, 0.0, 0.0), false),
            ResumeRefusal::OnGround { .. }
        ));
        assert!(matches!(
            refused(state(12.2, 4.8, -4.0), true),
            ResumeRefusal::SpinGone { .. }
        ));
        assert!(matches!(
            refused(state(12.2, 4.8, 9.0), true),
            ResumeRefusal::SpinGone { .. }
        ));
        let healthy = Engagement {
            health: MotorHealth::ALL_WORKING,
            ..e
        };
        assert!(matches!(
            healthy.check(&state(12.2, 4.8, -9.0), true),
            Err(ResumeRefusal::NoLoss(_))
        ));
    }

    #[test]
    fn the_file_round_trips_and_refuses_what_is_not_a_record() {
        let e = engagement(-10.0);
        let saved = SavedEngagement::new(&e, "paper", [1, 1], 1_798_000_000_000);
        let back = SavedEngagement::parse(&saved.to_json()).expect("parses");
        assert_eq!(back, saved);
        assert_eq!(back.engagement().unwrap(), e);
        assert!(matches!(
            SavedEngagement::parse("{\"format\": 1"),
            Err(SavedEngagementError::Parse(_))
        ));
        let other = saved
            .to_json()
            .replace(SAVED_ENGAGEMENT_FORMAT, "propguard-engagement-v0");
        assert!(matches!(
            SavedEngagement::parse(&other),
            Err(SavedEngagementError::Format(_))
        ));
        let working = SavedEngagement {
            first_failed: 1,
            ..saved.clone()
        };
        assert!(matches!(
            SavedEngagement::parse(&working.to_json()),
            Err(SavedEngagementError::Bad(_))
        ));
        let mask = SavedEngagement {
            health_mask: 0x3f,
            ..saved
        };
        assert!(matches!(
            SavedEngagement::parse(&mask.to_json()),
            Err(SavedEngagementError::Bad(_))
        ));
    }
}
