//! The autopilot on the other end of the link: which one it is (from its
//! HEARTBEAT), in which units its motor outputs arrive, and — for ArduPilot —
//! its motor curve, read from its own parameters, in both directions:
//! reported PWM → thrust for the detectors, thrust → PWM for the takeover
//! through `ardupilot/propguard_bridge.lua`.
//!
//! Units of the motor outputs the detectors read (as a fraction of a motor's
//! largest thrust, the airframe's `motor_max_thrust_n`):
//! - PropGuard's SITL: ACTUATOR_OUTPUT_STATUS, already normalized;
//! - PX4: ACTUATOR_OUTPUT_STATUS in PWM µs (PWM_MAIN_MIN..MAX, 1000..2000 by
//!   default; SIH's thrust is linear in `(pwm − min) / (max − min)`), 900 µs
//!   for a motor PX4 itself has stopped (disarmed value, or a failure it
//!   injected or detected);
//! - ArduPilot: SERVO_OUTPUT_RAW in PWM µs on the motor channels, through
//!   its mixer's thrust curve (AP_MotorsMulticopter: thrust t → throttle x
//!   with `t = (1 − e)·x + e·x²`, e = MOT_THST_EXPO; actuator
//!   `a = spin_min + (spin_max − spin_min)·x`; `pwm = pwm_min + (pwm_max − pwm_min)·a`).
//!
//! ACTUATOR_OUTPUT_STATUS's units are told apart by range (all four in
//! [−0.05, 1.05]: normalized; all in [500, 2500]: PWM), decided at the first
//! message that is one or the other, logged, and kept for the session; a
//! message that is neither is dropped and counted. A reported output more
//! than [`STOPPED_BELOW_MIN_US`] below PWM min is a motor the autopilot
//! has stopped (PX4's injected failure looks exactly like this).
//!
//! Written by hand: no crate knows these autopilot conventions.

use std::collections::BTreeMap;

use mavlink::dialects::ardupilotmega::{self as dialect, MavMessage};
use mavlink::MessageData;
use propguard_core::detect::VehicleTime;
use propguard_core::motors::MOTOR_COUNT;

use propguard_core::state::Telemetry;

/// A reported PWM this far below the PWM minimum is a stopped motor (µs).
pub const STOPPED_BELOW_MIN_US: f64 = 25.0;

/// Which autopilot streams to us.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Autopilot {
    /// PX4, or an autopilot that speaks like it (PropGuard's SITL).
    Px4,
    /// ArduPilot (ArduCopter).
    ArduPilot,
}

impl Autopilot {
    /// The flavour a HEARTBEAT announces (`None`: not an autopilot we know,
    /// e.g. a ground station's).
    pub fn from_heartbeat(d: &dialect::HEARTBEAT_DATA) -> Option<Autopilot> {
        use dialect::MavAutopilot as A;
        match d.autopilot {
            A::MAV_AUTOPILOT_PX4 | A::MAV_AUTOPILOT_GENERIC => Some(Autopilot::Px4),
            A::MAV_AUTOPILOT_ARDUPILOTMEGA => Some(Autopilot::ArduPilot),
            _ => None,
        }
    }

    /// The message carrying its motor outputs.
    pub fn output_stream(self) -> u32 {
        match self {
            Autopilot::Px4 => dialect::ACTUATOR_OUTPUT_STATUS_DATA::ID,
            Autopilot::ArduPilot => dialect::SERVO_OUTPUT_RAW_DATA::ID,
        }
    }

    /// Name for logs.
    pub fn name(self) -> &'static str {
        match self {
            Autopilot::Px4 => "px4",
            Autopilot::ArduPilot => "ardupilot",
        }
    }
}

/// ArduPilot's motor parameters that make no curve.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MotorCurveError {
    /// A parameter has not been received (yet).
    #[error("parameter {0} not received")]
    Missing(&'static str),
    /// The values received make no usable curve.
    #[error("ArduPilot motor parameters make no usable curve: {0:?}")]
    Unusable(MotorCurve),
}

/// ArduPilot's motor curve (AP_MotorsMulticopter), from its parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotorCurve {
    /// PWM at actuator 0 (µs).
    pub pwm_min_us: f64,
    /// PWM at actuator 1 (µs).
    pub pwm_max_us: f64,
    /// Actuator at zero thrust while flying (MOT_SPIN_MIN).
    pub spin_min: f64,
    /// Actuator at full thrust (MOT_SPIN_MAX).
    pub spin_max: f64,
    /// Thrust curve expo (MOT_THST_EXPO), in [−1, 1].
    pub expo: f64,
}

impl MotorCurve {
    /// The parameters it is read from. MOT_PWM_MIN/MAX of 0 mean "the
    /// throttle channel's range", RC3_MIN/RC3_MAX (AP_MotorsMulticopter::
    /// get_pwm_output_min/max).
    pub const PARAMS: [&'static str; 7] = [
        "MOT_PWM_MIN",
        "MOT_PWM_MAX",
        "MOT_SPIN_MIN",
        "MOT_SPIN_MAX",
        "MOT_THST_EXPO",
        "RC3_MIN",
        "RC3_MAX",
    ];

    /// The curve of these parameter values, or what is wrong with them.
    pub fn from_params(p: &BTreeMap<String, f64>) -> Result<MotorCurve, MotorCurveError> {
        let get = |k: &'static str| p.get(k).copied().ok_or(MotorCurveError::Missing(k));
        let (mut min, mut max) = (get("MOT_PWM_MIN")?, get("MOT_PWM_MAX")?);
        if min <= 0.0 || min >= max {
            (min, max) = (get("RC3_MIN")?, get("RC3_MAX")?);
        }
        let curve = MotorCurve {
            pwm_min_us: min,
            pwm_max_us: max,
            spin_min: get("MOT_SPIN_MIN")?,
            spin_max: get("MOT_SPIN_MAX")?,
            expo: get("MOT_THST_EXPO")?,
        };
        curve.validate()?;
        Ok(curve)
    }

    /// As recorded in the engagement file: PWM min, PWM max, spin min, spin max, expo.
    pub fn to_array(self) -> [f64; 5] {
        [
            self.pwm_min_us,
            self.pwm_max_us,
            self.spin_min,
            self.spin_max,
            self.expo,
        ]
    }

    /// From [`MotorCurve::to_array`], checked like one read from the parameters.
    pub fn from_array(a: [f64; 5]) -> Result<MotorCurve, MotorCurveError> {
        let curve = MotorCurve {
            pwm_min_us: a[0],
            pwm_max_us: a[1],
            spin_min: a[2],
            spin_max: a[3],
            expo: a[4],
        };
        curve.validate()?;
        Ok(curve)
    }

    fn validate(&self) -> Result<(), MotorCurveError> {
        let ok = (500.0..2500.0).contains(&self.pwm_min_us)
            && self.pwm_max_us > self.pwm_min_us + 100.0
            && self.pwm_max_us <= 2500.0
            && (0.0..1.0).contains(&self.spin_min)
            && self.spin_max > self.spin_min
            && self.spin_max <= 1.0
            && (-1.0..=1.0).contains(&self.expo);
        if ok {
            Ok(())
        } else {
            Err(MotorCurveError::Unusable(*self))
        }
    }

    /// PWM (µs) for normalized thrust `t` in [0, 1] (clamped).
    pub fn thrust_to_pwm(&self, t: f64) -> f64 {
        let t = t.clamp(0.0, 1.0);
        let e = self.expo;
        // Inverse of t = (1 − e)·x + e·x² (AP_MotorsMulticopter::apply_thrust_curve_and_volt_scaling).
        let x = if e.abs() < 1e-6 {
            t
        } else {
            (((e - 1.0) + ((1.0 - e) * (1.0 - e) + 4.0 * e * t).max(0.0).sqrt()) / (2.0 * e)).clamp(0.0, 1.0)
        };
        let a = self.spin_min + (self.spin_max - self.spin_min) * x;
        self.pwm_min_us + (self.pwm_max_us - self.pwm_min_us) * a
    }

    /// Normalized thrust in [0, 1] for a reported PWM (µs).
    pub fn pwm_to_thrust(&self, pwm_us: f64) -> f64 {
        let a = (pwm_us - self.pwm_min_us) / (self.pwm_max_us - self.pwm_min_us);
        let x = ((a - self.spin_min) / (self.spin_max - self.spin_min)).clamp(0.0, 1.0);
        ((1.0 - self.expo) * x + self.expo * x * x).clamp(0.0, 1.0)
    }
}

/// How reported motor outputs read.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum OutputUnits {
    /// Already thrust fractions in [0, 1].
    Normalized,
    /// PWM µs, thrust linear between `min_us` and `max_us` (PX4).
    Pwm {
        /// PWM at zero thrust.
        min_us: f64,
        /// PWM at full thrust.
        max_us: f64,
    },
    /// PWM µs through ArduPilot's curve.
    ArduPilot(MotorCurve),
}

impl OutputUnits {
    /// Thrust fraction and whether the autopilot has the motor stopped.
    pub fn read(&self, raw: f64) -> (f64, bool) {
        match *self {
            OutputUnits::Normalized => (raw.clamp(0.0, 1.0), false),
            OutputUnits::Pwm { min_us, max_us } => (
                ((raw - min_us) / (max_us - min_us)).clamp(0.0, 1.0),
                raw < min_us - STOPPED_BELOW_MIN_US,
            ),
            OutputUnits::ArduPilot(c) => (c.pwm_to_thrust(raw), raw < c.pwm_min_us - STOPPED_BELOW_MIN_US),
        }
    }
}

/// Turns the autopilot's motor-output messages into [`Telemetry::MotorOutputs`].
#[derive(Debug, Clone)]
pub struct OutputDecoder {
    /// The units, once known.
    pub units: Option<OutputUnits>,
    /// PX4's PWM range (from `[link]`).
    pwm_range_us: (f64, f64),
    /// SERVO_OUTPUT_RAW's 32-bit µs clock: last raw value and wraps seen.
    servo_clock: Option<(u32, u64)>,
    /// Messages dropped: units unknown or values of neither kind.
    pub rejected: u64,
}

impl OutputDecoder {
    /// A decoder for PX4 PWM in `pwm_range_us` (or normalized, told apart by range).
    pub fn new(pwm_range_us: (f64, f64)) -> OutputDecoder {
        OutputDecoder {
            units: None,
            pwm_range_us,
            servo_clock: None,
            rejected: 0,
        }
    }

    /// The motor outputs in `message`, if it carries them in known units.
    pub fn decode(&mut self, message: &MavMessage) -> Option<Telemetry> {
        match message {
            MavMessage::ACTUATOR_OUTPUT_STATUS(d) if d.active >= MOTOR_COUNT as u32 => {
                let raw: [f64; MOTOR_COUNT] = std::array::from_fn(|i| f64::from(d.actuator[i]));
                if self.units.is_none() {
                    self.units = self.classify(&raw);
                    if let Some(u) = self.units {
                        tracing::info!(units = ?u, "ACTUATOR_OUTPUT_STATUS units decided by range");
                    }
                }
                self.build(VehicleTime::from_us(d.time_usec), raw)
            }
            MavMessage::SERVO_OUTPUT_RAW(d) if d.port == 0 => {
                let t = self.servo_time(d.time_usec);
                let raw = [d.servo1_raw, d.servo2_raw, d.servo3_raw, d.servo4_raw].map(f64::from);
                if !matches!(self.units, Some(OutputUnits::ArduPilot(_))) {
                    self.rejected += 1; // the curve is not known yet
                    return None;
                }
                self.build(t, raw)
            }
            _ => None,
        }
    }

    /// Any telemetry in `message`: its motor outputs, or what [`crate::link::telemetry`] reads.
    pub fn telemetry(&mut self, message: &MavMessage) -> Option<Telemetry> {
        self.decode(message)
            .or_else(|| crate::protocol::telemetry(message))
    }

    fn classify(&self, raw: &[f64; MOTOR_COUNT]) -> Option<OutputUnits> {
        if raw.iter().all(|v| (-0.05..=1.05).contains(v)) {
            Some(OutputUnits::Normalized)
        } else if raw.iter().all(|v| (500.0..=2500.0).contains(v)) {
            Some(OutputUnits::Pwm {
                min_us: self.pwm_range_us.0,
                max_us: self.pwm_range_us.1,
            })
        } else {
            None
        }
    }

    fn build(&mut self, t: VehicleTime, raw: [f64; MOTOR_COUNT]) -> Option<Telemetry> {
        let Some(units) = self.units.filter(|_| raw.iter().all(|v| v.is_finite())) else {
            self.rejected += 1;
            return None;
        };
        if units != OutputUnits::Normalized && !raw.iter().all(|v| (0.0..=2500.0).contains(v)) {
            self.rejected += 1;
            return None;
        }
        let read = raw.map(|v| units.read(v));
        Some(Telemetry::MotorOutputs {
            t,
            command: read.map(|r| r.0),
            stopped: read.map(|r| r.1),
        })
    }

    /// SERVO_OUTPUT_RAW's µs stamp (32 bits, wraps every 71.6 min) on the 64-bit vehicle clock.
    fn servo_time(&mut self, raw: u32) -> VehicleTime {
        let (last, mut wraps) = self.servo_clock.unwrap_or((raw, 0));
        if raw < last && last - raw > u32::MAX / 2 {
            wraps += 1;
        }
        self.servo_clock = Some((raw, wraps));
        VehicleTime::from_us((wraps << 32) | u64::from(raw))
    }
}

/// PARAM_REQUEST_READ of `name` from `target`.
pub fn param_request(target: (u8, u8), name: &str) -> MavMessage {
    MavMessage::PARAM_REQUEST_READ(dialect::PARAM_REQUEST_READ_DATA {
        param_index: -1,
        target_system: target.0,
        target_component: target.1,
        param_id: name.into(),
    })
}

/// The name and value a PX4 PARAM_VALUE carries. PX4 sends an integer
/// parameter bytewise (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE): the
/// float's four bytes are the integer's, not its value converted.
pub fn px4_param_value(d: &dialect::PARAM_VALUE_DATA) -> Option<(String, f32)> {
    use dialect::MavParamType as T;
    let name = d.param_id.to_str().ok()?.trim_end_matches('\0').to_string();
    let bits = d.param_value.to_bits();
    let v = match d.param_type {
        T::MAV_PARAM_TYPE_REAL32 => d.param_value,
        T::MAV_PARAM_TYPE_INT32 => bits as i32 as f32,
        T::MAV_PARAM_TYPE_UINT32 => bits as f32,
        T::MAV_PARAM_TYPE_INT16 => bits as u16 as i16 as f32,
        T::MAV_PARAM_TYPE_UINT16 => bits as u16 as f32,
        T::MAV_PARAM_TYPE_INT8 => bits as u8 as i8 as f32,
        T::MAV_PARAM_TYPE_UINT8 => bits as u8 as f32,
        _ => return None,
    };
    v.is_finite().then_some((name, v))
}

/// The name and value a PARAM_VALUE carries.
pub fn param_value(d: &dialect::PARAM_VALUE_DATA) -> Option<(String, f64)> {
    let name = d.param_id.to_str().ok()?.trim_end_matches('\0').to_string();
    let v = f64::from(d.param_value);
    v.is_finite().then_some((name, v))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The SITL's copter defaults: PWM 1000..2000, spin 0.15..0.95, expo 0.65.
    fn sitl_curve() -> MotorCurve {
        MotorCurve {
            pwm_min_us: 1000.0,
            pwm_max_us: 2000.0,
            spin_min: 0.15,
            spin_max: 0.95,
            expo: 0.65,
        }
    }

    #[test]
    fn the_ardupilot_curve_round_trips_and_is_monotonic() {
        let c = sitl_curve();
        let mut last = 0.0;
        for i in 0..=100 {
            let t = f64::from(i) / 100.0;
            let pwm = c.thrust_to_pwm(t);
            assert!(pwm > last, "monotonic at {t}");
            last = pwm;
            assert!((c.pwm_to_thrust(pwm) - t).abs() < 1e-9, "round trip at {t}");
        }
        assert!((c.thrust_to_pwm(0.0) - 1150.0).abs() < 1e-9);
        assert!((c.thrust_to_pwm(1.0) - 1950.0).abs() < 1e-9);
        // Expo bends it: half thrust needs less than half the throttle range... above the linear point.
        assert!(c.thrust_to_pwm(0.5) > 1550.0);
    }

    #[test]
    fn params_make_a_curve_or_say_which_is_missing() {
        let mut p: BTreeMap<String, f64> = [
            ("MOT_PWM_MIN", 0.0),
            ("MOT_PWM_MAX", 0.0),
            ("MOT_SPIN_MIN", 0.15),
            ("MOT_SPIN_MAX", 0.95),
            ("MOT_THST_EXPO", 0.65),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        let e = MotorCurve::from_params(&p).unwrap_err();
        assert_eq!(e, MotorCurveError::Missing("RC3_MIN"), "{e}");
        p.insert("RC3_MIN".into(), 1000.0);
        p.insert("RC3_MAX".into(), 2000.0);
        assert_eq!(MotorCurve::from_params(&p).unwrap(), sitl_curve());
        p.insert("MOT_SPIN_MAX".into(), 0.1);
        assert!(MotorCurve::from_params(&p).is_err());
    }

    fn aos(values: [f32; 4]) -> MavMessage {
        let mut actuator = [0.0; 32];
        actuator[..4].copy_from_slice(&values);
        MavMessage::ACTUATOR_OUTPUT_STATUS(dialect::ACTUATOR_OUTPUT_STATUS_DATA {
            time_usec: 1_000_000,
            active: 4,
            actuator,
        })
    }

    fn outputs(t: Option<Telemetry>) -> ([f64; 4], [bool; 4]) {
        match t {
            Some(Telemetry::MotorOutputs { command, stopped, .. }) => (command, stopped),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn px4_pwm_is_read_as_thrust_and_its_stopped_motor_is_seen() {
        let mut d = OutputDecoder::new((1000.0, 2000.0));
        let (c, s) = outputs(d.decode(&aos([1500.0, 1250.0, 2000.0, 900.0])));
        assert_eq!(c, [0.5, 0.25, 1.0, 0.0]);
        assert_eq!(s, [false, false, false, true]);
        // Idle at PWM min is not a stop.
        let (_, s) = outputs(d.decode(&aos([1000.0, 1000.0, 1000.0, 1000.0])));
        assert_eq!(s, [false; 4]);
    }

    #[test]
    fn normalized_outputs_stay_normalized_and_nonsense_is_dropped() {
        let mut d = OutputDecoder::new((1000.0, 2000.0));
        assert_eq!(
            d.decode(&aos([100.0, 0.5, 0.5, 0.5])),
            None,
            "neither kind: dropped"
        );
        assert_eq!(d.units, None);
        let (c, s) = outputs(d.decode(&aos([0.5, 0.25, 0.0, 1.0])));
        assert_eq!((c, s), ([0.5, 0.25, 0.0, 1.0], [false; 4]));
        assert_eq!(d.units, Some(OutputUnits::Normalized));
        assert_eq!(d.rejected, 1);
    }

    fn servo(t_us: u32, pwm: [u16; 4]) -> MavMessage {
        MavMessage::SERVO_OUTPUT_RAW(dialect::SERVO_OUTPUT_RAW_DATA {
            time_usec: t_us,
            servo1_raw: pwm[0],
            servo2_raw: pwm[1],
            servo3_raw: pwm[2],
            servo4_raw: pwm[3],
            ..Default::default()
        })
    }

    #[test]
    fn servo_output_raw_waits_for_the_curve_and_its_clock_unwraps() {
        let mut d = OutputDecoder::new((1000.0, 2000.0));
        assert_eq!(d.decode(&servo(10, [1500; 4])), None, "no curve yet");
        let c = sitl_curve();
        d.units = Some(OutputUnits::ArduPilot(c));
        let hover = c.thrust_to_pwm(0.4).round() as u16;
        let Some(Telemetry::MotorOutputs { t, command, .. }) = d.decode(&servo(u32::MAX - 5, [hover; 4]))
        else {
            panic!()
        };
        assert!((command[0] - 0.4).abs() < 2e-3);
        assert_eq!(t.as_us(), u64::from(u32::MAX - 5));
        let Some(Telemetry::MotorOutputs { t, .. }) = d.decode(&servo(4, [hover; 4])) else {
            panic!()
        };
        assert_eq!(t.as_us(), (1u64 << 32) + 4, "wrapped forward, not back");
    }

    #[test]
    fn flavours_come_from_the_heartbeat() {
        let hb = |a| dialect::HEARTBEAT_DATA {
            autopilot: a,
            ..Default::default()
        };
        use dialect::MavAutopilot as A;
        assert_eq!(
            Autopilot::from_heartbeat(&hb(A::MAV_AUTOPILOT_PX4)),
            Some(Autopilot::Px4)
        );
        assert_eq!(
            Autopilot::from_heartbeat(&hb(A::MAV_AUTOPILOT_ARDUPILOTMEGA)),
            Some(Autopilot::ArduPilot)
        );
        assert_eq!(Autopilot::from_heartbeat(&hb(A::MAV_AUTOPILOT_INVALID)), None);
    }
}
