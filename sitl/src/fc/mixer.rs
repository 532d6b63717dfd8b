//! Mixer: collective thrust (N) and body torque (N·m) → normalized commands
//! of the four motors, with PX4's sequential desaturation ("airmode off").
//!
//! The allocation is the inverse of the airframe's effectiveness matrix with
//! all four motors working ([`Airframe::effectiveness`]): the flight
//! controller has no fault tolerance and always assumes every motor works.
//! A motor's command is its thrust divided by `motor_max_thrust_n`.
//!
//! When the exact solution does not fit into `[min_command, 1]`, the mixer
//! gives things up in PX4's order (`ControlAllocationSequentialDesaturation::
//! mixAirmodeDisabled`):
//! 1. roll and pitch with the collective: the collective may be *lowered*
//!    to bring motors off the top (never raised);
//! 2. then roll, then pitch, is reduced until the motors fit;
//! 3. yaw is added last and reduced first (with a 15 % head-room above full
//!    thrust so that some yaw remains at full power), then the collective
//!    is lowered again if needed.
//!
//! Roll and pitch thus have priority over yaw, and attitude authority is
//! kept by giving up collective thrust. Contract: the output is always in
//! `[min_command, 1]`, finite, and reports which torque axes could not be
//! delivered (for the rate integrators' anti-windup).

use nalgebra::{Matrix4, Vector3, Vector4};
use propguard_core::motors::{MotorHealth, MOTOR_COUNT};
use propguard_core::Airframe;

/// Head-room above full thrust that the yaw desaturation may use (PX4's MINIMUM_YAW_MARGIN).
const MINIMUM_YAW_MARGIN: f64 = 0.15;

/// A torque or thrust shortfall smaller than this counts as delivered (N·m).
const SATURATION_EPS: f64 = 1e-7;

/// What the mixer produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MixerOutput {
    /// Normalized commands M1..M4 in `[min_command, 1]`.
    pub commands: [f64; MOTOR_COUNT],
    /// Collective thrust the commands make (N).
    pub collective_n: f64,
    /// Body torque the commands make (N·m).
    pub torque_n_m: Vector3<f64>,
    /// Per axis: more positive torque was asked for than delivered.
    pub saturated_positive: [bool; 3],
    /// Per axis: more negative torque was asked for than delivered.
    pub saturated_negative: [bool; 3],
}

/// Allocation for one airframe with all four motors working.
#[derive(Debug, Clone)]
pub struct Mixer {
    /// Wrench (collective N, torque x, y, z N·m) per newton of each motor.
    effectiveness: Matrix4<f64>,
    /// Normalized command per unit of wrench: the inverse of `effectiveness` / max thrust.
    mix: Matrix4<f64>,
    max_thrust_n: f64,
}

impl Mixer {
    /// Mixer for `airframe` (all motors working).
    pub fn new(airframe: &Airframe) -> Mixer {
        let b = airframe.effectiveness(MotorHealth::ALL_WORKING);
        let effectiveness = Matrix4::from_fn(|r, c| b[r][c]);
        let inverse = effectiveness
            .try_inverse()
            .or_else(|| effectiveness.pseudo_inverse(1e-12).ok())
            .unwrap_or_else(Matrix4::zeros);
        let max_thrust_n = airframe.motor_max_thrust_n;
        Mixer {
            effectiveness,
            mix: inverse / max_thrust_n,
            max_thrust_n,
        }
    }

    /// Commands for `collective_n` and `torque_n_m`, each motor in `[min_command, 1]`.
    /// Non-finite inputs give every motor `min_command` and flag every axis.
    pub fn mix(&self, collective_n: f64, torque_n_m: &Vector3<f64>, min_command: f64) -> MixerOutput {
        let min = min_command.clamp(0.0, 1.0);
        let max = 1.0;
        if !collective_n.is_finite() || torque_n_m.iter().any(|t| !t.is_finite()) {
            return self.output([min; MOTOR_COUNT], &Vector3::repeat(f64::INFINITY));
        }
        let col = |i: usize| -> Vector4<f64> { self.mix.column(i).into_owned() };
        let (thrust_col, roll_col, pitch_col, yaw_col) = (col(0), col(1), col(2), col(3));

        // Roll and pitch with the collective.
        let mut sp = thrust_col * collective_n + roll_col * torque_n_m.x + pitch_col * torque_n_m.y;
        desaturate(&mut sp, &thrust_col, min, max, true);
        desaturate(&mut sp, &roll_col, min, max, false);
        desaturate(&mut sp, &pitch_col, min, max, false);

        // Yaw last, given up first.
        sp += yaw_col * torque_n_m.z;
        desaturate(
            &mut sp,
            &yaw_col,
            min,
            max + (max - min) * MINIMUM_YAW_MARGIN,
            false,
        );
        desaturate(&mut sp, &thrust_col, min, max, true);

        let commands: [f64; MOTOR_COUNT] = std::array::from_fn(|i| sp[i].clamp(min, max));
        self.output(commands, torque_n_m)
    }

    /// Wrench (collective N, torque N·m) that normalized `commands` make with all motors working.
    pub fn wrench(&self, commands: &[f64; MOTOR_COUNT]) -> (f64, Vector3<f64>) {
        let thrust = Vector4::from_fn(|i, _| commands[i] * self.max_thrust_n);
        let w = self.effectiveness * thrust;
        (w[0], Vector3::new(w[1], w[2], w[3]))
    }

    fn output(&self, commands: [f64; MOTOR_COUNT], wanted_torque_n_m: &Vector3<f64>) -> MixerOutput {
        let (collective_n, torque_n_m) = self.wrench(&commands);
        let short = wanted_torque_n_m - torque_n_m;
        MixerOutput {
            commands,
            collective_n,
            torque_n_m,
            saturated_positive: std::array::from_fn(|i| short[i] > SATURATION_EPS),
            saturated_negative: std::array::from_fn(|i| short[i] < -SATURATION_EPS),
        }
    }
}

/// PX4's `computeDesaturationGain`: how far to move along `direction` so
/// that the motors leave their limits as much as possible.
fn desaturation_gain(sp: &Vector4<f64>, direction: &Vector4<f64>, min: f64, max: f64) -> f64 {
    let (mut k_min, mut k_max) = (0.0_f64, 0.0_f64);
    for i in 0..MOTOR_COUNT {
        if direction[i].abs() < f64::EPSILON {
            continue;
        }
        for bound in [min, max] {
            let outside = if bound == min { sp[i] < min } else { sp[i] > max };
            if outside {
                let k = (bound - sp[i]) / direction[i];
                k_min = k_min.min(k);
                k_max = k_max.max(k);
            }
        }
    }
    k_min + k_max
}

/// PX4's `desaturateActuators`: one full and one half correction along
/// `direction`. With `reduce_only` the move is skipped when it would go
/// along `+direction` (for the collective column, whose entries are
/// positive, that means the collective is only ever lowered).
fn desaturate(sp: &mut Vector4<f64>, direction: &Vector4<f64>, min: f64, max: f64, reduce_only: bool) {
    let gain = desaturation_gain(sp, direction, min, max);
    if reduce_only && gain > 0.0 {
        return;
    }
    *sp += direction * gain;
    let gain = 0.5 * desaturation_gain(sp, direction, min, max);
    if reduce_only && gain > 0.0 {
        return;
    }
    *sp += direction * gain;
}

#[cfg(test)]
mod tests {
    use super::*;
    use propguard_core::Motor;

    fn mixer() -> (Airframe, Mixer) {
        let a = Airframe::paper();
        let m = Mixer::new(&a);
        (a, m)
    }

    #[test]
    fn hover_gives_equal_commands() {
        let (a, m) = mixer();
        let out = m.mix(a.weight_n(), &Vector3::zeros(), 0.05);
        let expected = a.hover_thrust_per_motor_n() / a.motor_max_thrust_n;
        assert!(
            out.commands.iter().all(|c| (c - expected).abs() < 1e-12),
            "{out:?}"
        );
        assert!((out.collective_n - a.weight_n()).abs() < 1e-9);
    }

    #[test]
    fn unsaturated_wrench_is_delivered_exactly() {
        let (a, m) = mixer();
        let torque = Vector3::new(0.05, -0.03, 0.01);
        let out = m.mix(a.weight_n(), &torque, 0.05);
        assert!((out.torque_n_m - torque).norm() < 1e-12);
        assert!((out.collective_n - a.weight_n()).abs() < 1e-9);
        assert_eq!(out.saturated_positive, [false; 3]);
        assert_eq!(out.saturated_negative, [false; 3]);
        // Positive roll (right wing down) needs more thrust on the left motors (M2, M3).
        let out = m.mix(a.weight_n(), &Vector3::new(0.05, 0.0, 0.0), 0.05);
        assert!(out.commands[Motor::M3.index()] > out.commands[Motor::M1.index()]);
        assert!(out.commands[Motor::M2.index()] > out.commands[Motor::M4.index()]);
    }

    #[test]
    fn yaw_is_given_up_before_roll_and_pitch() {
        let (a, m) = mixer();
        let torque = Vector3::new(0.15, 0.1, 0.2);
        let out = m.mix(a.weight_n(), &torque, 0.05);
        assert!((out.torque_n_m.x - torque.x).abs() < 1e-9, "{out:?}");
        assert!((out.torque_n_m.y - torque.y).abs() < 1e-9, "{out:?}");
        assert!(out.torque_n_m.z < torque.z && out.torque_n_m.z > 0.0);
        assert!(out.saturated_positive[2] && !out.saturated_positive[0] && !out.saturated_positive[1]);
    }

    #[test]
    fn collective_is_lowered_to_keep_roll_at_full_thrust() {
        let (a, m) = mixer();
        let torque = Vector3::new(0.3, 0.0, 0.0);
        let out = m.mix(4.0 * a.motor_max_thrust_n, &torque, 0.05);
        assert!((out.torque_n_m.x - torque.x).abs() < 1e-9, "{out:?}");
        assert!(out.collective_n < 4.0 * a.motor_max_thrust_n);
    }

    #[test]
    fn outputs_stay_in_range_for_any_demand() {
        let (_, m) = mixer();
        for &t in &[-10.0, 0.0, 1.0, 30.0, 100.0] {
            for &tau in &[-5.0, -0.1, 0.0, 0.2, 5.0] {
                let out = m.mix(t, &Vector3::new(tau, -tau, 2.0 * tau), 0.05);
                assert!(
                    out.commands.iter().all(|c| (0.05..=1.0).contains(c)),
                    "{t} {tau} {out:?}"
                );
            }
        }
        let out = m.mix(f64::NAN, &Vector3::zeros(), 0.05);
        assert_eq!(out.commands, [0.05; 4]);
        assert!(out.saturated_positive.iter().all(|s| *s));
    }
}
