//! The rotational model of the residual detector: what angular acceleration
//! the motor commands should produce.
//!
//! Per body axis `a` (x roll, y pitch, z yaw), over one gyro interval:
//! ```text
//! α̂_a = Σ_i c_ia + coupling_a·ω_b·ω_c − damping_a·ω_a + bias_a
//! c_ia = inv_inertia_a·B_ia·f̄_i + rotor_a·ρ_ia          (motor i's share)
//! ```
//! `f̄_i` is motor i's mean thrust over the interval from the first-order lag
//! ([`super::align::MotorLag`]), `B_ia` its torque per newton
//! ([`crate::Airframe::torque_per_thrust`]), `ω` the mean measured body rate,
//! `coupling_a` the rigid-body term of `−ω × Iω` (`(I_y − I_z)/I_x` for x and
//! cyclic), `damping_a = c_rot/I_a`. The rotor term (optional,
//! [`ResidualModel::rotor_terms`]) carries the rotors' angular momentum
//! `h_i = J_r·Ω_i·spin_i` with `Ω_i = √(f_i/k_f)`: `ρ_x = −q·Ω̄_i·spin_i`,
//! `ρ_y = p·Ω̄_i·spin_i` (from `−ω × h`) and `ρ_z = −Ω̇_i·spin_i` (spin-up
//! reaction), with `rotor_a = J_r/I_a`.
//!
//! Everything is linear in the per-axis coefficients of [`AxisModel`], which
//! is what [`super::identify`] estimates. A lost motor `k` removes its share
//! `c_k` from the prediction: that vector is the signature the detector looks for.

use serde::{Deserialize, Serialize};

use crate::airframe::Airframe;
use crate::motors::{Motor, MotorHealth, MOTOR_COUNT};

/// Coefficients of one body axis (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AxisModel {
    /// 1 / inertia about this axis (1/(kg·m²)).
    pub inv_inertia_per_kg_m2: f64,
    /// Rigid-body coupling coefficient of `ω_b·ω_c` (dimensionless).
    pub coupling: f64,
    /// Rotational drag over inertia (1/s).
    pub damping_per_s: f64,
    /// Rotor inertia over body inertia (dimensionless).
    pub rotor: f64,
    /// Constant angular acceleration (rad/s²): a trim the identification found.
    pub bias_rad_s2: f64,
}

/// Number of regressors per axis (the coefficients of [`AxisModel`], in order).
pub const REGRESSORS: usize = 5;

impl AxisModel {
    /// Coefficients as a vector in regressor order.
    pub fn to_array(&self) -> [f64; REGRESSORS] {
        [
            self.inv_inertia_per_kg_m2,
            self.coupling,
            self.damping_per_s,
            self.rotor,
            self.bias_rad_s2,
        ]
    }

    /// From a vector in regressor order.
    pub fn from_array(v: [f64; REGRESSORS]) -> AxisModel {
        AxisModel {
            inv_inertia_per_kg_m2: v[0],
            coupling: v[1],
            damping_per_s: v[2],
            rotor: v[3],
            bias_rad_s2: v[4],
        }
    }
}

/// A model that cannot be used.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
#[error("residual model field `{field}` = {value}: {reason}")]
pub struct ModelError {
    /// Which field.
    pub field: &'static str,
    /// The value.
    pub value: f64,
    /// Why not.
    pub reason: &'static str,
}

/// The residual detector's model of one vehicle; serializable so that an
/// identified model can be saved per vehicle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResidualModel {
    /// Largest thrust of one motor (N): command 1.0.
    pub max_thrust_n: f64,
    /// Torque per newton of thrust of each motor about x, y, z (N·m/N).
    pub torque_per_thrust_m: [[f64; 3]; MOTOR_COUNT],
    /// Rotor spin sign along body z per motor (CCW −1).
    pub spin_z: [f64; MOTOR_COUNT],
    /// Thrust per rotor speed squared (N·s²/rad²), for rotor speeds.
    pub rotor_thrust_coefficient_n_s2: f64,
    /// Motor time constant (s).
    pub motor_time_constant_s: f64,
    /// A command acts this long after its stamp (s); negative if stamped late.
    pub command_delay_s: f64,
    /// Whether the rotor-momentum terms are used.
    pub rotor_terms: bool,
    /// Per-axis coefficients x, y, z.
    pub axes: [AxisModel; 3],
    /// Standard deviation of the healthy residual per axis at `nominal_interval_s` (rad/s²).
    pub residual_std_rad_s2: [f64; 3],
    /// Gyro interval the standard deviations refer to (s); they scale with 1/interval.
    pub nominal_interval_s: f64,
    /// How wrong the model may be besides the gyro noise (default none: the
    /// healthy residual is the noise alone).
    #[serde(default)]
    pub uncertainty: ModelUncertainty,
}

/// How far the real vehicle may differ from the model, as a standard
/// deviation of the predicted angular acceleration that adds (in squares)
/// to the gyro noise's, per axis and interval. A model fitted to one exact
/// vehicle needs none; the nominal model of a preset flown on a vehicle of
/// the envelope ([`crate::envelope`]) does: an unknown command latency makes
/// every command step look like a lost motor, a thrust mismatch or an
/// offset centre of mass like a partly lost one, an inertia error turns the
/// spin's coupling into a torque nobody commanded. Large only while the
/// prediction is large or changing, it leaves a hovering vehicle judged as
/// sharply as before.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelUncertainty {
    /// Relative error of each motor's torque: `× Σᵢ |cᵢ|` (rad/s²).
    pub motor_relative: f64,
    /// Relative error of the inertia: `× (|Σᵢ cᵢ| + |coupling·ω_b·ω_c|)`.
    pub inertia_relative: f64,
    /// Timing error of the commands (s): `× |d(Σᵢ cᵢ)/dt|`.
    pub timing_s: f64,
}

impl ModelUncertainty {
    /// For the envelope of DESIGN.md (motors ±5 %, centre of mass ≤ 1 cm,
    /// inertia ±25 %, lag 20–60 ms and latency 0–20 ms): chosen with `eval
    /// system --uncertainty` on calibration seed 8001 (20 h on four motors)
    /// for no false verdict at the least latency (docs/envelope.md); the
    /// motor term is below the mismatch because the debounce already
    /// tolerates a steady bias.
    pub const ENVELOPE: ModelUncertainty = ModelUncertainty {
        motor_relative: 0.045,
        inertia_relative: 0.35,
        timing_s: 0.03,
    };

    /// Check the numbers.
    pub fn validate(&self) -> Result<(), ModelError> {
        for (field, value, max) in [
            ("uncertainty.motor_relative", self.motor_relative, 1.0),
            ("uncertainty.inertia_relative", self.inertia_relative, 1.0),
            ("uncertainty.timing_s", self.timing_s, 0.5),
        ] {
            if !(value.is_finite() && (0.0..=max).contains(&value)) {
                return Err(ModelError {
                    field,
                    value,
                    reason: "must be finite, ≥ 0 and at most 1 (0.5 s for timing)",
                });
            }
        }
        Ok(())
    }

    /// The variance it adds on one axis (rad²/s⁴): `motor_abs = Σᵢ |cᵢ|`,
    /// `motor_net = Σᵢ cᵢ`, `coupling` the rigid-body term, `motor_rate`
    /// the change of `motor_net` per second.
    pub fn variance(&self, motor_abs: f64, motor_net: f64, coupling: f64, motor_rate: f64) -> f64 {
        let m = self.motor_relative * motor_abs;
        let i = self.inertia_relative * (motor_net.abs() + coupling.abs());
        let t = self.timing_s * motor_rate;
        m * m + i * i + t * t
    }
}

impl ResidualModel {
    /// The nominal model of `airframe`, with the healthy residual's standard
    /// deviation that of a gyro difference: `√2·gyro_noise_rad_s / interval`.
    pub fn from_airframe(airframe: &Airframe, gyro_noise_rad_s: f64, interval_s: f64) -> ResidualModel {
        let [ix, iy, iz] = airframe.inertia_kg_m2;
        let c = airframe.rotational_drag_n_m_s_rad;
        let j = airframe.rotor_inertia_kg_m2;
        let axis = |i: f64, coupling: f64| AxisModel {
            inv_inertia_per_kg_m2: 1.0 / i,
            coupling,
            damping_per_s: c / i,
            rotor: j / i,
            bias_rad_s2: 0.0,
        };
        let std = std::f64::consts::SQRT_2 * gyro_noise_rad_s.max(1e-4) / interval_s;
        ResidualModel {
            max_thrust_n: airframe.motor_max_thrust_n,
            torque_per_thrust_m: Motor::ALL.map(|m| airframe.torque_per_thrust(m)),
            spin_z: Motor::ALL.map(|m| m.spin().z_sign()),
            rotor_thrust_coefficient_n_s2: airframe.rotor_thrust_coefficient_n_s2,
            motor_time_constant_s: airframe.motor_time_constant_s,
            command_delay_s: 0.0,
            rotor_terms: true,
            axes: [
                axis(ix, (iy - iz) / ix),
                axis(iy, (iz - ix) / iy),
                axis(iz, (ix - iy) / iz),
            ],
            residual_std_rad_s2: [std; 3],
            nominal_interval_s: interval_s,
            uncertainty: ModelUncertainty::default(),
        }
    }

    /// Inertia implied by the model per axis (kg·m²).
    pub fn inertia_kg_m2(&self) -> [f64; 3] {
        self.axes.map(|a| 1.0 / a.inv_inertia_per_kg_m2)
    }

    /// Check every number.
    pub fn validate(&self) -> Result<(), ModelError> {
        let positive = |field: &'static str, value: f64| {
            if value.is_finite() && value > 0.0 {
                Ok(())
            } else {
                Err(ModelError {
                    field,
                    value,
                    reason: "must be finite and > 0",
                })
            }
        };
        let finite = |field: &'static str, value: f64| {
            if value.is_finite() {
                Ok(())
            } else {
                Err(ModelError {
                    field,
                    value,
                    reason: "must be finite",
                })
            }
        };
        positive("max_thrust_n", self.max_thrust_n)?;
        positive(
            "rotor_thrust_coefficient_n_s2",
            self.rotor_thrust_coefficient_n_s2,
        )?;
        positive("motor_time_constant_s", self.motor_time_constant_s)?;
        positive("nominal_interval_s", self.nominal_interval_s)?;
        finite("command_delay_s", self.command_delay_s)?;
        for a in &self.axes {
            positive("axes.inv_inertia_per_kg_m2", a.inv_inertia_per_kg_m2)?;
            for v in a.to_array() {
                finite("axes", v)?;
            }
        }
        for s in self.residual_std_rad_s2 {
            positive("residual_std_rad_s2", s)?;
        }
        self.uncertainty.validate()?;
        for row in &self.torque_per_thrust_m {
            for v in row {
                finite("torque_per_thrust_m", *v)?;
            }
        }
        Ok(())
    }

    /// Command delay in whole microseconds.
    pub fn command_delay_us(&self) -> i64 {
        (self.command_delay_s * 1e6).round() as i64
    }

    /// Regressors of one interval per axis and per motor, before summing over
    /// motors: `shares[i][a] = [B_ia·f̄_i, 0, 0, ρ_ia, 0]`, plus the motor-free
    /// part `[0, ω_b·ω_c, −ω_a, 0, 1]` per axis.
    pub fn regressors(
        &self,
        mean_thrust_n: &[f64; MOTOR_COUNT],
        thrust0_n: &[f64; MOTOR_COUNT],
        thrust1_n: &[f64; MOTOR_COUNT],
        mean_rate: &[f64; 3],
        dt_s: f64,
    ) -> Regressors {
        let [p, q, r] = *mean_rate;
        let mut motor = [[[0.0; 2]; 3]; MOTOR_COUNT];
        let inv_k = 1.0 / self.rotor_thrust_coefficient_n_s2;
        for i in 0..MOTOR_COUNT {
            let (mut rho_xy, mut rho_z) = (0.0, 0.0);
            if self.rotor_terms {
                let w0 = (thrust0_n[i].max(0.0) * inv_k).sqrt() * self.spin_z[i];
                let w1 = (thrust1_n[i].max(0.0) * inv_k).sqrt() * self.spin_z[i];
                rho_xy = 0.5 * (w0 + w1);
                rho_z = -(w1 - w0) / dt_s;
            }
            let b = &self.torque_per_thrust_m[i];
            motor[i] = [
                [b[0] * mean_thrust_n[i], -q * rho_xy],
                [b[1] * mean_thrust_n[i], p * rho_xy],
                [b[2] * mean_thrust_n[i], rho_z],
            ];
        }
        Regressors {
            motor,
            body: [[q * r, -p], [r * p, -q], [p * q, -r]],
        }
    }
}

/// The regressors of one interval (see [`ResidualModel::regressors`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Regressors {
    /// Per motor, per axis: torque regressor `B_ia·f̄_i` and rotor regressor `ρ_ia`.
    pub motor: [[[f64; 2]; 3]; MOTOR_COUNT],
    /// Per axis: coupling regressor `ω_b·ω_c` and damping regressor `−ω_a`.
    pub body: [[f64; 2]; 3],
}

impl Regressors {
    /// Full regressor vector of axis `a` summed over the `working` motors.
    pub fn axis(&self, a: usize, working: MotorHealth) -> [f64; REGRESSORS] {
        let mut torque = 0.0;
        let mut rotor = 0.0;
        for m in working.working() {
            torque += self.motor[m.index()][a][0];
            rotor += self.motor[m.index()][a][1];
        }
        [torque, self.body[a][0], self.body[a][1], rotor, 1.0]
    }

    /// Motor `i`'s share of the predicted angular acceleration (rad/s²).
    pub fn share(&self, model: &ResidualModel, i: usize) -> [f64; 3] {
        std::array::from_fn(|a| {
            let ax = &model.axes[a];
            ax.inv_inertia_per_kg_m2 * self.motor[i][a][0] + ax.rotor * self.motor[i][a][1]
        })
    }

    /// Predicted angular acceleration with the `working` motors (rad/s²).
    pub fn predict(&self, model: &ResidualModel, working: MotorHealth) -> [f64; 3] {
        std::array::from_fn(|a| {
            let x = self.axis(a, working);
            let c = model.axes[a].to_array();
            (0..REGRESSORS).map(|j| x[j] * c[j]).sum()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nominal_model_matches_the_airframe() {
        let a = Airframe::paper();
        let m = ResidualModel::from_airframe(&a, 0.02, 0.01);
        m.validate().unwrap();
        let i = m.inertia_kg_m2();
        assert!((i[0] - 7e-3).abs() < 1e-15 && (i[2] - 12e-3).abs() < 1e-15);
        assert!((m.residual_std_rad_s2[0] - 2.828).abs() < 1e-3);
        // x coupling (Iy − Iz)/Ix.
        assert!((m.axes[0].coupling - (7e-3 - 12e-3) / 7e-3).abs() < 1e-12);
    }

    #[test]
    fn equal_hover_thrust_predicts_no_rotation() {
        let m = ResidualModel::from_airframe(&Airframe::paper(), 0.02, 0.01);
        let f = [0.98; 4];
        let x = m.regressors(&f, &f, &f, &[0.0; 3], 0.01);
        let p = x.predict(&m, MotorHealth::ALL_WORKING);
        assert!(p.iter().all(|v| v.abs() < 1e-9), "{p:?}");
        // Without M1, the body rolls left, pitches up, and yaws negative.
        let p = x.predict(&m, MotorHealth::ALL_WORKING.with_failed(Motor::M1));
        let share = x.share(&m, 0);
        for a in 0..3 {
            assert!((p[a] + share[a]).abs() < 1e-9);
        }
        assert!(p[0] > 0.0 && p[1] < 0.0 && p[2] < 0.0, "{p:?}");
    }

    #[test]
    fn spin_up_of_a_ccw_rotor_yaws_the_body_positive() {
        let m = ResidualModel::from_airframe(&Airframe::paper(), 0.02, 0.01);
        let f0 = [1.0; 4];
        let mut f1 = f0;
        f1[0] = 1.5;
        let x = m.regressors(&f0, &f0, &f1, &[0.0; 3], 0.01);
        // Rotor regressor of M1 on z: −Ω̇·spin = −(Ω̇)(−1) > 0: the reaction yaws the body +.
        assert!(x.motor[0][2][1] > 0.0);
    }
}
