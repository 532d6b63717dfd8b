//! Gains and limits of the built-in flight controller, derived from the airframe.
//!
//! Every gain is expressed in the units of the *kinematics* it shapes, so
//! that one set serves every airframe:
//! - position loop: velocity setpoint per metre of error (`1/s`);
//! - velocity loop: acceleration setpoint per m/s of error (`1/s`) and per
//!   metre of integrated error (`1/s²`); the thrust is `mass × acceleration`;
//! - attitude loop: body-rate setpoint per radian of error (`1/s`);
//! - rate loop: angular acceleration per rad/s of error (`1/s`) and per rad
//!   of integrated error (`1/s²`); the torque is `inertia × angular acceleration`.
//!
//! The rate loop's bandwidth is set from the motor time constant τ (the
//! slowest element of the inner loop): `kp_rate ≈ 0.6/τ` keeps ≈ 55° of phase
//! margin with the 100 Hz sample-and-hold. The attitude loop runs ≈ 3× slower
//! than the rate loop and the velocity loop ≈ 2× slower than the attitude
//! loop, as in PX4's defaults (rate ≫ attitude 6.5 ≫ velocity 1.8 ≫ position
//! 0.95), but stiffer than PX4's defaults because the presets have a
//! thrust-to-weight ratio of 3.3–4.6 and hold position in 2 m/s gusts.
//!
//! Yaw is different: the physics models the rotors' inertia, and a change
//! of the yaw thrust split spins rotors up and down, whose reaction torque
//! dwarfs the drag torque `κ·T` at the rate loop's frequencies (see
//! [`yaw_reaction_time_s`]). The yaw-rate gains are derived from that ratio
//! so that the 100 Hz loop does not oscillate at 50 Hz.
//!
//! Values for the presets (`paper`, `mueller2014`, both τ = 0.03 s):
//! rate P 20 / 20 1/s and I 40 / 40 1/s² (roll, pitch); yaw-rate P 1.52 and
//! I 10.1 (`paper`, c/κ = 0.79 s) or P 0.29 and I 1.95 (`mueller2014`,
//! c/κ = 4.1 s); attitude 7 / 7 / 3 1/s with yaw weight 0.4; velocity
//! P 3.5 1/s, I 1.5 1/s² (xy) and P 4 1/s, I 2 1/s² (z); position 1.4 1/s.
//! See the field docs for the limits.

use propguard_core::frame::GRAVITY_M_S2;
use propguard_core::motors::{MotorHealth, MOTOR_COUNT};
use propguard_core::Airframe;

/// Every gain and limit of the cascade. Build with [`Gains::for_airframe`];
/// fields are public so that tests and tools can detune them.
#[derive(Debug, Clone, PartialEq)]
pub struct Gains {
    // ---- position (P) -------------------------------------------------------
    /// Horizontal position gain: velocity setpoint per metre of error (1/s).
    pub kp_pos_xy_1_s: f64,
    /// Vertical position gain (1/s).
    pub kp_pos_z_1_s: f64,

    // ---- velocity (PI, tracking anti-windup) --------------------------------
    /// Horizontal velocity gain: acceleration per m/s of error (1/s).
    pub kp_vel_xy_1_s: f64,
    /// Horizontal velocity integral gain: acceleration per metre of integrated error (1/s²).
    pub ki_vel_xy_1_s2: f64,
    /// Vertical velocity gain (1/s).
    pub kp_vel_z_1_s: f64,
    /// Vertical velocity integral gain (1/s²).
    pub ki_vel_z_1_s2: f64,
    /// Largest horizontal speed setpoint (m/s).
    pub max_vel_xy_m_s: f64,
    /// Largest climb speed setpoint in hold (m/s).
    pub max_vel_up_m_s: f64,
    /// Largest descent speed setpoint in hold (m/s).
    pub max_vel_down_m_s: f64,
    /// Climb speed during take-off (m/s), PX4's MPC_TKO_SPEED.
    pub takeoff_speed_m_s: f64,
    /// Descent speed while landing (m/s), PX4's MPC_LAND_SPEED.
    pub land_speed_m_s: f64,
    /// Largest horizontal acceleration setpoint (m/s²).
    pub max_acc_xy_m_s2: f64,
    /// Largest upward acceleration setpoint (m/s²).
    pub max_acc_up_m_s2: f64,
    /// Largest downward acceleration setpoint (m/s²).
    pub max_acc_down_m_s2: f64,
    /// Largest magnitude of each velocity integrator (m/s²).
    pub max_vel_int_m_s2: f64,
    /// Largest tilt of the thrust vector (rad), PX4's MPC_TILTMAX_AIR.
    pub max_tilt_rad: f64,
    /// Smallest collective thrust in flight (N), PX4's MPC_THR_MIN.
    pub min_collective_n: f64,
    /// Largest collective thrust (N), PX4's MPC_THR_MAX.
    pub max_collective_n: f64,

    // ---- attitude (P on the quaternion error) ------------------------------
    /// Roll/pitch attitude gain: body-rate setpoint per radian (1/s).
    pub kp_att_rp_1_s: f64,
    /// Yaw attitude gain (1/s).
    pub kp_att_yaw_1_s: f64,
    /// Fraction of a heading error kept when the tilt is also wrong (PX4's
    /// MC_YAW_WEIGHT, 0..1): roll and pitch are corrected first.
    pub yaw_weight: f64,
    /// Largest roll/pitch rate setpoint (rad/s).
    pub max_rate_rp_rad_s: f64,
    /// Largest yaw rate setpoint (rad/s).
    pub max_rate_yaw_rad_s: f64,
    /// How fast the heading setpoint turns towards the target heading (rad/s),
    /// PX4's MPC_YAWRAUTO_MAX.
    pub max_yaw_slew_rad_s: f64,

    // ---- body rate (PI, per axis roll / pitch / yaw) -------------------------
    /// Rate gain: angular acceleration per rad/s of error (1/s).
    pub kp_rate_1_s: [f64; 3],
    /// Rate integral gain: angular acceleration per rad of integrated error (1/s²).
    pub ki_rate_1_s2: [f64; 3],
    /// Largest magnitude of each rate integrator (rad/s²).
    pub max_rate_int_rad_s2: [f64; 3],

    // ---- vehicle ------------------------------------------------------------
    /// Mass (kg): thrust = mass × specific force.
    pub mass_kg: f64,
    /// Inertia diagonal (kg·m²): torque = inertia × angular acceleration.
    pub inertia_kg_m2: [f64; 3],
    /// Motor command while armed (idle on the ground, and the floor in flight).
    pub idle_command: f64,
}

/// Largest loop gain of the yaw-rate loop at high frequency (through the rotors' reaction).
const YAW_FAST_LOOP_GAIN: f64 = 1.2;
/// Target yaw-rate bandwidth (rad/s), set through the yaw-rate integral gain.
const YAW_RATE_BANDWIDTH_RAD_S: f64 = 8.0;

/// Ratio `c/κ` (s) of the rotors' reaction impulse to the drag torque per
/// newton of yaw thrust split, at hover: `c = J_r / (2·√(k_f·T_hover))`.
/// 0 when the rotors have no inertia.
pub fn yaw_reaction_time_s(airframe: &Airframe) -> f64 {
    let hover_n = airframe.hover_thrust_per_motor_n();
    let c = airframe.rotor_inertia_kg_m2 / (2.0 * (airframe.rotor_thrust_coefficient_n_s2 * hover_n).sqrt());
    c / airframe.yaw_moment_coefficient_m
}

impl Gains {
    /// Gains for `airframe`, tuned on the `paper` and `mueller2014` presets.
    pub fn for_airframe(airframe: &Airframe) -> Gains {
        let tau_s = airframe.motor_time_constant_s;
        // Rate-loop bandwidth from the motor lag (20 1/s at τ = 30 ms), kept in
        // a range where the 100 Hz loop and the outer loops stay well separated.
        let kp_rate_rp = (0.6 / tau_s).clamp(8.0, 30.0);
        let kp_att_rp = (kp_rate_rp / 2.85).min(7.0);
        let max_collective_n = 0.9 * MOTOR_COUNT as f64 * airframe.motor_max_thrust_n;

        // Integrator limits: 30 % (roll, pitch) and 100 % (yaw, where the
        // integrator carries most of the command, see below) of the angular
        // acceleration the motors can make about each axis from hover.
        let b = airframe.effectiveness(MotorHealth::ALL_WORKING);
        let hover_n = airframe.hover_thrust_per_motor_n();
        let max_alpha = |axis: usize| {
            let torque: f64 = (0..MOTOR_COUNT)
                .map(|m| b[axis + 1][m].abs() * hover_n.min(airframe.motor_max_thrust_n - hover_n))
                .sum();
            torque / airframe.inertia_kg_m2[axis]
        };

        // Yaw: a change of the yaw thrust split spins two rotors up and two
        // down, and the rotors' reaction adds an impulse `c·Δu` (c = J_r·dΩ/dT
        // at hover) to the drag torque `κ·u`. Above `κ/c` rad/s the reaction
        // dominates, so the yaw rate responds *proportionally* to the command:
        // the P gain must keep `kp · c/κ` (the loop gain at high frequency)
        // near 1 or the 100 Hz loop oscillates at 50 Hz; the integral gain
        // then sets the yaw-rate bandwidth (≈ ki · c/κ).
        let reaction_s = yaw_reaction_time_s(airframe);
        let kp_rate_yaw = if reaction_s > 0.0 {
            (YAW_FAST_LOOP_GAIN / reaction_s).min(kp_rate_rp / 2.0)
        } else {
            kp_rate_rp / 2.0
        };
        let ki_rate_yaw = if reaction_s > 0.0 {
            (YAW_RATE_BANDWIDTH_RAD_S / reaction_s).min(kp_rate_rp)
        } else {
            kp_rate_rp
        };

        Gains {
            kp_pos_xy_1_s: 1.4,
            kp_pos_z_1_s: 1.4,
            kp_vel_xy_1_s: 3.5,
            ki_vel_xy_1_s2: 1.5,
            kp_vel_z_1_s: 4.0,
            ki_vel_z_1_s2: 2.0,
            max_vel_xy_m_s: 5.0,
            max_vel_up_m_s: 2.0,
            max_vel_down_m_s: 1.0,
            takeoff_speed_m_s: 1.0,
            land_speed_m_s: 0.7,
            max_acc_xy_m_s2: 5.0,
            max_acc_up_m_s2: 4.0,
            max_acc_down_m_s2: 3.0,
            max_vel_int_m_s2: GRAVITY_M_S2 / 2.0,
            max_tilt_rad: 35f64.to_radians(),
            min_collective_n: (0.1 * max_collective_n).min(0.5 * airframe.weight_n()),
            max_collective_n,
            kp_att_rp_1_s: kp_att_rp,
            kp_att_yaw_1_s: 3.0,
            yaw_weight: 0.4,
            max_rate_rp_rad_s: 220f64.to_radians(),
            max_rate_yaw_rad_s: 120f64.to_radians(),
            max_yaw_slew_rad_s: 60f64.to_radians(),
            kp_rate_1_s: [kp_rate_rp, kp_rate_rp, kp_rate_yaw],
            ki_rate_1_s2: [2.0 * kp_rate_rp, 2.0 * kp_rate_rp, ki_rate_yaw],
            max_rate_int_rad_s2: [0.3 * max_alpha(0), 0.3 * max_alpha(1), max_alpha(2)],
            mass_kg: airframe.mass_kg,
            inertia_kg_m2: airframe.inertia_kg_m2,
            idle_command: 0.05,
        }
    }

    /// Collective thrust that holds a level hover (N).
    pub fn hover_collective_n(&self) -> f64 {
        self.mass_kg * GRAVITY_M_S2
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_get_finite_positive_gains_and_separated_loops() {
        for name in Airframe::PRESETS {
            let a = Airframe::preset(name).unwrap();
            let g = Gains::for_airframe(&a);
            let all = [
                g.kp_pos_xy_1_s,
                g.kp_vel_xy_1_s,
                g.ki_vel_xy_1_s2,
                g.kp_att_rp_1_s,
                g.kp_rate_1_s[0],
                g.max_rate_int_rad_s2[0],
                g.max_rate_int_rad_s2[2],
                g.min_collective_n,
            ];
            assert!(all.iter().all(|v| v.is_finite() && *v > 0.0), "{name}: {g:?}");
            // Each loop slower than the one inside it.
            assert!(g.kp_rate_1_s[0] > 2.5 * g.kp_att_rp_1_s);
            assert!(g.kp_att_rp_1_s > 1.5 * g.kp_vel_xy_1_s);
            assert!(g.kp_vel_xy_1_s > 2.0 * g.kp_pos_xy_1_s);
            // The thrust range contains a hover.
            assert!(
                g.min_collective_n < g.hover_collective_n() && g.hover_collective_n() < g.max_collective_n
            );
        }
    }

    #[test]
    fn yaw_rate_gain_keeps_the_rotor_reaction_loop_gain_near_one() {
        for name in Airframe::PRESETS {
            let a = Airframe::preset(name).unwrap();
            let g = Gains::for_airframe(&a);
            let fast_loop_gain = g.kp_rate_1_s[2] * yaw_reaction_time_s(&a);
            // Stable at the 50 Hz Nyquist frequency with the 30 ms motor lag:
            // below (1 + e^(−dt/τ)) / (1 − e^(−dt/τ)) ≈ 6, and here well damped.
            assert!(
                fast_loop_gain <= YAW_FAST_LOOP_GAIN + 1e-12,
                "{name}: {fast_loop_gain}"
            );
        }
        let mut a = Airframe::paper();
        a.rotor_inertia_kg_m2 = 0.0;
        assert_eq!(yaw_reaction_time_s(&a), 0.0);
        assert!(Gains::for_airframe(&a).kp_rate_1_s[2] > 5.0);
    }

    #[test]
    fn slower_motors_get_a_slower_rate_loop() {
        let mut a = Airframe::paper();
        let fast = Gains::for_airframe(&a).kp_rate_1_s[0];
        a.motor_time_constant_s = 0.06;
        assert!(Gains::for_airframe(&a).kp_rate_1_s[0] < fast);
    }
}
