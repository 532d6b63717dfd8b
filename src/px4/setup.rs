//! Whether PX4's own failsafes would fight a takeover, from its parameters:
//! checked before the daemon may engage, so that a PX4 set up to terminate
//! the flight or to leave offboard mode on a motor failure is refused with
//! the parameter to change, instead of being found out in the air.
//!
//! Read from PX4's commander (src/modules/commander/failsafe/failsafe.cpp of
//! the snapshot in ../shared/REAL-AUTOPILOTS.md):
//! - The failure detector's attitude trigger (`FD_FAIL_R`, `FD_FAIL_P`:
//!   tilt in degrees, 0 = off) is a critical failure; once past the takeoff
//!   lockdown window PX4 **terminates the flight** on it unless the
//!   flight-termination circuit breaker is engaged (`CBRK_FLIGHTTERM` =
//!   121212, PX4's default). A vehicle recovering from a motor loss tilts.
//! - PX4's own motor-failure detection (`FD_ACT_EN` = 1) acts with
//!   `COM_ACT_FAIL_ACT`: 0 warns; 1–3 switch to Hold, Land or Return,
//!   which leaves offboard mode and takes the motors back from the daemon
//!   on a vehicle that PX4 cannot fly on three motors; 4 terminates.

/// The flight-termination circuit breaker's "engaged" value: no termination.
pub const CBRK_FLIGHTTERM_KEY: f32 = 121_212.0;

/// PX4 is set up to fight a takeover.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Px4SetupError {
    /// A parameter the check needs was not reported.
    #[error("PX4 parameter {0} is missing")]
    Missing(&'static str),
    /// Flight termination on the attitude trigger.
    #[error(
        "PX4 would terminate the flight when the recovering vehicle tilts past FD_FAIL_R = {roll_deg}° / \
         FD_FAIL_P = {pitch_deg}° (CBRK_FLIGHTTERM = {breaker}): set CBRK_FLIGHTTERM = 121212, or FD_FAIL_R = \
         FD_FAIL_P = 0"
    )]
    TerminatesOnTilt {
        /// `FD_FAIL_R` (deg).
        roll_deg: f32,
        /// `FD_FAIL_P` (deg).
        pitch_deg: f32,
        /// `CBRK_FLIGHTTERM`.
        breaker: f32,
    },
    /// PX4's motor-failure failsafe takes the vehicle back.
    #[error(
        "PX4 would {action} on its own motor-failure detection (FD_ACT_EN = 1, COM_ACT_FAIL_ACT = {value}) and \
         take the motors back: set COM_ACT_FAIL_ACT = 0 (warning only) or FD_ACT_EN = 0"
    )]
    ActsOnMotorFailure {
        /// `COM_ACT_FAIL_ACT`.
        value: f32,
        /// What it does.
        action: &'static str,
    },
}

/// Check PX4's parameters (`param(name)`: the value PX4 reported).
pub fn check(param: impl Fn(&str) -> Option<f32>) -> Result<(), Px4SetupError> {
    let get = |name: &'static str| param(name).ok_or(Px4SetupError::Missing(name));
    let breaker = get("CBRK_FLIGHTTERM")?;
    let (roll_deg, pitch_deg) = (get("FD_FAIL_R")?, get("FD_FAIL_P")?);
    if breaker != CBRK_FLIGHTTERM_KEY && (roll_deg > 0.0 || pitch_deg > 0.0) {
        return Err(Px4SetupError::TerminatesOnTilt {
            roll_deg,
            pitch_deg,
            breaker,
        });
    }
    if get("FD_ACT_EN")? != 0.0 {
        let value = get("COM_ACT_FAIL_ACT")?;
        let action = match value as i32 {
            0 => None,
            1 => Some("switch to Hold"),
            2 => Some("switch to Land"),
            3 => Some("switch to Return"),
            _ => Some("terminate the flight"),
        };
        if let Some(action) = action {
            return Err(Px4SetupError::ActsOnMotorFailure { value, action });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// PX4's defaults (commander_params.c, failure_detector_params.c, circuit_breaker_params.c).
    fn defaults(name: &str) -> Option<f32> {
        Some(match name {
            "CBRK_FLIGHTTERM" => 121_212.0,
            "FD_FAIL_R" | "FD_FAIL_P" => 60.0,
            "FD_ACT_EN" => 0.0,
            "COM_ACT_FAIL_ACT" => 0.0,
            _ => return None,
        })
    }

    fn with<'a>(changes: &'a [(&'static str, f32)]) -> impl Fn(&str) -> Option<f32> + 'a {
        move |name| {
            changes
                .iter()
                .find(|(n, _)| *n == name)
                .map(|(_, v)| *v)
                .or_else(|| defaults(name))
        }
    }

    #[test]
    fn px4_defaults_let_a_takeover_fly() {
        assert_eq!(check(defaults), Ok(()));
        assert_eq!(check(with(&[("FD_ACT_EN", 1.0)])), Ok(()), "warning only");
    }

    #[test]
    fn termination_on_tilt_is_refused_unless_the_trigger_is_off() {
        let err = check(with(&[("CBRK_FLIGHTTERM", 0.0)])).unwrap_err();
        assert!(matches!(err, Px4SetupError::TerminatesOnTilt { .. }));
        assert!(err.to_string().contains("CBRK_FLIGHTTERM = 121212"), "{err}");
        let off = [("CBRK_FLIGHTTERM", 0.0), ("FD_FAIL_R", 0.0), ("FD_FAIL_P", 0.0)];
        assert_eq!(check(with(&off)), Ok(()));
    }

    #[test]
    fn px4s_own_motor_failure_failsafe_is_refused_by_what_it_does() {
        for (value, action) in [(1.0, "Hold"), (2.0, "Land"), (3.0, "Return"), (4.0, "terminate")] {
            let err = check(with(&[("FD_ACT_EN", 1.0), ("COM_ACT_FAIL_ACT", value)])).unwrap_err();
            assert!(err.to_string().contains(action), "{err}");
        }
        assert_eq!(check(with(&[("COM_ACT_FAIL_ACT", 2.0)])), Ok(()), "detection off");
    }

    #[test]
    fn a_missing_parameter_is_named() {
        let missing = |name: &str| if name == "FD_FAIL_P" { None } else { defaults(name) };
        assert_eq!(check(missing), Err(Px4SetupError::Missing("FD_FAIL_P")));
    }
}
