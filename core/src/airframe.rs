//! The vehicle's physical parameters, presets, and validated TOML loading.
//!
//! A preset's doc comment names the source of every value; values that the
//! source does not give are chosen from the literature and marked as such.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::envelope::{Envelope, EnvelopeError};
use crate::motors::{Motor, MotorHealth, MOTOR_COUNT};

/// How the motors sit on the frame. Only PX4 Quad-X is modelled.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum MotorLayout {
    /// PX4 Quad-X: arms at ±45° and ±135°, numbering of [`Motor`].
    #[default]
    QuadX,
}

/// Physical parameters of a quadrotor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Airframe {
    /// Name shown in logs and model metadata.
    pub name: String,
    /// Total mass (kg).
    pub mass_kg: f64,
    /// Distance from the centre to each rotor (m).
    pub arm_length_m: f64,
    /// Principal moments of inertia about body x, y, z (kg·m²).
    pub inertia_kg_m2: [f64; 3],
    /// Rotor drag torque per newton of thrust (m): yaw torque = this × thrust.
    pub yaw_moment_coefficient_m: f64,
    /// Largest thrust one motor makes (N).
    pub motor_max_thrust_n: f64,
    /// First-order time constant of a motor's thrust response (s).
    pub motor_time_constant_s: f64,
    /// Linear air drag per axis, force = −coefficient × air-relative velocity (N·s/m).
    pub linear_drag_n_s_m: f64,
    /// Rotational drag, torque = −coefficient × body rate (N·m·s/rad).
    pub rotational_drag_n_m_s_rad: f64,
    /// Inertia of one rotor (propeller + motor bell) about its axis (kg·m²), for gyroscopic torques.
    pub rotor_inertia_kg_m2: f64,
    /// Thrust per rotor speed squared (N·s²/rad²): thrust = k × ω², used to get rotor speed.
    pub rotor_thrust_coefficient_n_s2: f64,
    /// Motor arrangement.
    #[serde(default)]
    pub layout: MotorLayout,
    /// Whether the rigid body's gyroscopic coupling `ω × (Iω + h)` acts
    /// (default true: physics). `false` only to match a simulator that
    /// integrates `ω̇ = τ / I` without it — ArduPilot's SITL does
    /// (libraries/SITL/SIM_Aircraft.cpp); a spinning 3-motor vehicle
    /// depends on the coupling, so a policy trained with it tumbles there.
    #[serde(default = "coupled")]
    pub rigid_body_coupling: bool,
    /// Each motor's thrust as a fraction of `motor_max_thrust_n` (default
    /// 1: matched motors). The simulator flies it; the decision core's
    /// allocation assumes matched motors.
    #[serde(default = "matched", skip_serializing_if = "is_matched")]
    pub motor_thrust_scale: [f64; MOTOR_COUNT],
    /// Centre of mass relative to the rotors' centre, body forward and
    /// right (m); the rotors' torques act about it. Default 0.
    #[serde(default, skip_serializing_if = "is_zero2")]
    pub center_of_mass_offset_m: [f64; 2],
    /// Time from a motor command to the motor (s): the link, the
    /// autopilot's mixer and the ESC. The simulator delays every command by
    /// it (to its physics step); default 0.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub command_latency_s: f64,
    /// How far the real vehicle may differ from this one, for the
    /// evaluations' `--vehicle envelope` and the randomized training
    /// (default: [`Envelope::DESIGN`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub envelope: Option<Envelope>,
}

fn coupled() -> bool {
    true
}

fn matched() -> [f64; MOTOR_COUNT] {
    [1.0; MOTOR_COUNT]
}

fn is_matched(s: &[f64; MOTOR_COUNT]) -> bool {
    *s == matched()
}

fn is_zero2(v: &[f64; 2]) -> bool {
    *v == [0.0; 2]
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

/// A bad airframe: which field, and why.
#[derive(Debug, thiserror::Error)]
pub enum AirframeError {
    /// A field has a value that makes no physical sense.
    #[error("airframe field `{field}` = {value}: {reason}")]
    Invalid {
        /// TOML field name.
        field: &'static str,
        /// The rejected value.
        value: f64,
        /// What a valid value looks like.
        reason: &'static str,
    },
    /// The TOML text does not parse into an airframe.
    #[error("airframe TOML: {0}")]
    Parse(#[from] toml::de::Error),
    /// The file could not be read.
    #[error("airframe file {path}: {source}")]
    Io {
        /// The path given.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The `[envelope]` table is not valid.
    #[error("airframe [envelope]: {0}")]
    Envelope(#[source] Box<EnvelopeError>),
    /// Neither a preset name nor a readable file.
    #[error("unknown airframe `{0}`: expected `paper`, `mueller2014` or a path to a .toml file")]
    Unknown(String),
}

impl Airframe {
    /// Names of the built-in presets.
    pub const PRESETS: [&'static str; 2] = ["paper", "mueller2014"];

    /// The airframe of the paper (Arasanipalai et al.): 0.4 kg, 0.17 m arm,
    /// Ixx = Iyy = 7e-3, Izz = 12e-3 kg·m², yaw moment coefficient 0.016 m,
    /// 4.5 N per motor (the clip of the authors' RaisimGym simulator).
    ///
    /// Not given by the paper, chosen: motor time constant 0.03 s (small
    /// brushless motors with ESCs measure 20–50 ms); rotational drag
    /// 2e-3 N·m·s/rad and linear drag 0.1 N·s/m (the order of small
    /// quadrotors' identified drag); rotor inertia 1.2e-5 kg·m² (a 5 g, 6-inch
    /// propeller ≈ 1e-5 plus the motor bell) and thrust coefficient
    /// 1e-6 N·s²/rad² (4.5 N near 2,100 rad/s).
    pub fn paper() -> Airframe {
        Airframe {
            name: "paper".into(),
            mass_kg: 0.4,
            arm_length_m: 0.17,
            inertia_kg_m2: [7e-3, 7e-3, 12e-3],
            yaw_moment_coefficient_m: 0.016,
            motor_max_thrust_n: 4.5,
            motor_time_constant_s: 0.03,
            linear_drag_n_s_m: 0.1,
            rotational_drag_n_m_s_rad: 2e-3,
            rotor_inertia_kg_m2: 1.2e-5,
            rotor_thrust_coefficient_n_s2: 1e-6,
            layout: MotorLayout::QuadX,
            rigid_body_coupling: true,
            motor_thrust_scale: matched(),
            center_of_mass_offset_m: [0.0; 2],
            command_latency_s: 0.0,
            envelope: None,
        }
    }

    /// The vehicle of Mueller & D'Andrea (2014), "Stability and control of a
    /// quadrocopter despite the complete loss of one, two, or three
    /// propellers", as the paper quotes it: 0.5 kg, 0.17 m arm,
    /// Ixx = Iyy = 3.2e-3, Izz = 5.5e-3 kg·m², yaw moment coefficient 2.75e-3 m.
    ///
    /// Not in the quoted data, chosen: 4.0 N per motor (thrust/weight ≈ 3.3),
    /// and the same motor lag, drag and rotor values as [`Airframe::paper`].
    pub fn mueller2014() -> Airframe {
        Airframe {
            name: "mueller2014".into(),
            mass_kg: 0.5,
            inertia_kg_m2: [3.2e-3, 3.2e-3, 5.5e-3],
            yaw_moment_coefficient_m: 2.75e-3,
            motor_max_thrust_n: 4.0,
            ..Airframe::paper()
        }
    }

    /// A preset by name.
    pub fn preset(name: &str) -> Option<Airframe> {
        match name {
            "paper" => Some(Airframe::paper()),
            "mueller2014" => Some(Airframe::mueller2014()),
            _ => None,
        }
    }

    /// A preset name, or else a path to a TOML file.
    pub fn resolve(name_or_path: &str) -> Result<Airframe, AirframeError> {
        if let Some(a) = Airframe::preset(name_or_path) {
            return Ok(a);
        }
        let path = Path::new(name_or_path);
        if path.extension().is_some_and(|e| e == "toml") || path.exists() {
            return Airframe::from_file(path);
        }
        Err(AirframeError::Unknown(name_or_path.to_string()))
    }

    /// Read and validate a TOML file (a regular file).
    pub fn from_file(path: &Path) -> Result<Airframe, AirframeError> {
        let io = |source| AirframeError::Io {
            path: path.display().to_string(),
            source,
        };
        // A device or FIFO (`/dev/zero`) would be read forever.
        if !std::fs::metadata(path).map_err(io)?.is_file() {
            return Err(io(std::io::Error::other("not a regular file")));
        }
        let text = std::fs::read_to_string(path).map_err(io)?;
        Airframe::from_toml_str(&text)
    }

    /// Parse and validate TOML text.
    pub fn from_toml_str(text: &str) -> Result<Airframe, AirframeError> {
        let airframe: Airframe = toml::from_str(text)?;
        airframe.validate()?;
        Ok(airframe)
    }

    /// Check every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), AirframeError> {
        fn positive(field: &'static str, value: f64) -> Result<(), AirframeError> {
            if value.is_finite() && value > 0.0 {
                Ok(())
            } else {
                Err(AirframeError::Invalid {
                    field,
                    value,
                    reason: "must be a finite number > 0",
                })
            }
        }
        fn non_negative(field: &'static str, value: f64) -> Result<(), AirframeError> {
            if value.is_finite() && value >= 0.0 {
                Ok(())
            } else {
                Err(AirframeError::Invalid {
                    field,
                    value,
                    reason: "must be a finite number ≥ 0",
                })
            }
        }
        positive("mass_kg", self.mass_kg)?;
        positive("arm_length_m", self.arm_length_m)?;
        for (i, field) in [
            "inertia_kg_m2[0] (Ixx)",
            "inertia_kg_m2[1] (Iyy)",
            "inertia_kg_m2[2] (Izz)",
        ]
        .into_iter()
        .enumerate()
        {
            positive(field, self.inertia_kg_m2[i])?;
        }
        let [ixx, iyy, izz] = self.inertia_kg_m2;
        if ixx + iyy < izz || ixx + izz < iyy || iyy + izz < ixx {
            return Err(AirframeError::Invalid {
                field: "inertia_kg_m2",
                value: izz,
                reason: "violates the triangle inequality of a rigid body (Ixx + Iyy ≥ Izz, …)",
            });
        }
        positive("yaw_moment_coefficient_m", self.yaw_moment_coefficient_m)?;
        positive("motor_max_thrust_n", self.motor_max_thrust_n)?;
        positive("motor_time_constant_s", self.motor_time_constant_s)?;
        non_negative("linear_drag_n_s_m", self.linear_drag_n_s_m)?;
        non_negative("rotational_drag_n_m_s_rad", self.rotational_drag_n_m_s_rad)?;
        non_negative("rotor_inertia_kg_m2", self.rotor_inertia_kg_m2)?;
        positive(
            "rotor_thrust_coefficient_n_s2",
            self.rotor_thrust_coefficient_n_s2,
        )?;
        for (i, field) in [
            "motor_thrust_scale[0] (M1)",
            "motor_thrust_scale[1] (M2)",
            "motor_thrust_scale[2] (M3)",
            "motor_thrust_scale[3] (M4)",
        ]
        .into_iter()
        .enumerate()
        {
            positive(field, self.motor_thrust_scale[i])?;
        }
        let [ox, oy] = self.center_of_mass_offset_m;
        let offset_m = ox.hypot(oy);
        if !(offset_m.is_finite() && offset_m < 0.5 * self.arm_length_m) {
            return Err(AirframeError::Invalid {
                field: "center_of_mass_offset_m",
                value: offset_m,
                reason: "must be finite and less than half the arm length",
            });
        }
        if !(self.command_latency_s.is_finite() && (0.0..1.0).contains(&self.command_latency_s)) {
            return Err(AirframeError::Invalid {
                field: "command_latency_s",
                value: self.command_latency_s,
                reason: "must be a finite number of seconds in [0, 1)",
            });
        }
        if let Some(e) = &self.envelope {
            e.validate().map_err(|e| AirframeError::Envelope(Box::new(e)))?;
        }
        let weight_n = self.mass_kg * crate::frame::GRAVITY_M_S2;
        let lift_n: f64 = self.motor_max_thrusts_n().iter().sum();
        if lift_n <= weight_n {
            return Err(AirframeError::Invalid {
                field: "motor_max_thrust_n",
                value: self.motor_max_thrust_n,
                reason: "four motors at full thrust cannot lift the mass",
            });
        }
        Ok(())
    }

    /// Weight (N).
    pub fn weight_n(&self) -> f64 {
        self.mass_kg * crate::frame::GRAVITY_M_S2
    }

    /// Thrust per motor that holds a level hover with all four motors (N).
    pub fn hover_thrust_per_motor_n(&self) -> f64 {
        self.weight_n() / MOTOR_COUNT as f64
    }

    /// Motor position relative to the centre of mass in the body frame (m):
    /// (forward, right, 0).
    pub fn motor_position_body_m(&self, motor: Motor) -> [f64; 3] {
        let [x, y] = motor.arm_direction();
        let [ox, oy] = self.center_of_mass_offset_m;
        [x * self.arm_length_m - ox, y * self.arm_length_m - oy, 0.0]
    }

    /// The envelope a real vehicle of this airframe is drawn from.
    pub fn envelope(&self) -> Envelope {
        self.envelope.unwrap_or(Envelope::DESIGN)
    }

    /// Largest thrust of each motor (N): `motor_max_thrust_n` × its scale.
    pub fn motor_max_thrusts_n(&self) -> [f64; MOTOR_COUNT] {
        self.motor_thrust_scale.map(|s| s * self.motor_max_thrust_n)
    }

    /// Torque about body x, y, z (N·m) per newton of thrust of `motor`:
    /// roll = −y·f, pitch = x·f (thrust acts along −z), yaw = −spin·κ·f.
    pub fn torque_per_thrust(&self, motor: Motor) -> [f64; 3] {
        let [x, y, _] = self.motor_position_body_m(motor);
        [-y, x, -motor.spin().z_sign() * self.yaw_moment_coefficient_m]
    }

    /// Effectiveness of each motor's thrust on (collective thrust N, roll, pitch, yaw N·m),
    /// with failed motors' columns zero. Row-major 4×4: `[row][motor]`.
    pub fn effectiveness(&self, health: MotorHealth) -> [[f64; MOTOR_COUNT]; 4] {
        let mut b = [[0.0; MOTOR_COUNT]; 4];
        for m in health.working() {
            let t = self.torque_per_thrust(m);
            b[0][m.index()] = 1.0;
            b[1][m.index()] = t[0];
            b[2][m.index()] = t[1];
            b[3][m.index()] = t[2];
        }
        b
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid() {
        for name in Airframe::PRESETS {
            Airframe::preset(name).unwrap().validate().unwrap();
        }
    }

    #[test]
    fn toml_round_trip() {
        let a = Airframe::mueller2014();
        let text = toml::to_string(&a).unwrap();
        assert_eq!(Airframe::from_toml_str(&text).unwrap(), a);
    }

    #[test]
    fn negative_mass_names_the_field() {
        let mut a = Airframe::paper();
        a.mass_kg = -1.0;
        let text = toml::to_string(&a).unwrap();
        let err = Airframe::from_toml_str(&text).unwrap_err().to_string();
        assert!(err.contains("mass_kg"), "{err}");
    }

    #[test]
    fn zero_inertia_names_the_field() {
        let mut a = Airframe::paper();
        a.inertia_kg_m2[2] = 0.0;
        let err = Airframe::from_toml_str(&toml::to_string(&a).unwrap())
            .unwrap_err()
            .to_string();
        assert!(err.contains("Izz"), "{err}");
    }

    #[test]
    fn unknown_field_and_missing_file_are_errors() {
        let mut text = toml::to_string(&Airframe::paper()).unwrap();
        text.push_str("\nmass_lb = 1.0\n");
        assert!(Airframe::from_toml_str(&text)
            .unwrap_err()
            .to_string()
            .contains("mass_lb"));
        assert!(matches!(
            Airframe::resolve("no/such/file.toml"),
            Err(AirframeError::Io { .. })
        ));
        assert!(matches!(
            Airframe::resolve("nonsense"),
            Err(AirframeError::Unknown(_))
        ));
    }

    #[test]
    fn ccw_motors_yaw_the_body_positive() {
        let a = Airframe::paper();
        assert!(a.torque_per_thrust(Motor::M1)[2] > 0.0);
        assert!(a.torque_per_thrust(Motor::M2)[2] > 0.0);
        assert!(a.torque_per_thrust(Motor::M3)[2] < 0.0);
        // Front-right motor: rolls left (−), pitches nose up (+).
        let t = a.torque_per_thrust(Motor::M1);
        assert!(t[0] < 0.0 && t[1] > 0.0);
    }
}
