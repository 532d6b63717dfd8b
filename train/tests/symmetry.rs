//! Equivariance: a policy trained for M1 lost, flying M2/M3/M4 lost through
//! the airframe symmetry, produces exactly the mirrored/rotated flight.

use nalgebra::{UnitQuaternion, Vector3};
use propguard_core::motors::{Motor, MotorHealth};
use propguard_core::observation::ObservationV1;
use propguard_core::symmetry::Symmetry;
use propguard_core::Airframe;
use propguard_sitl::{BodyState, Failure, Sim, SimConfig};
use propguard_train::env::{default_target, ActionMap};
use propguard_train::nn::Mlp;
use rand::SeedableRng;

fn fly(airframe: &Airframe, map: &ActionMap, policy: &Mlp, start: BodyState, steps: usize) -> Vec<BodyState> {
    let failures = Failure::lost_from_start(map.health());
    let mut sim = Sim::new(SimConfig {
        failures,
        ..SimConfig::new(airframe.clone())
    })
    .unwrap();
    sim.set_state(start);
    let target = default_target();
    (0..steps)
        .map(|_| {
            let b = *sim.state();
            let o = ObservationV1::new(
                &b.rotation(),
                &b.position_ned_m,
                &target,
                &b.velocity_ned_m_s,
                &b.rate_body_rad_s,
            );
            let obs = map.policy_input(&o);
            let action = policy.predict(&obs);
            sim.step(&map.commands(&b.rotation(), &b.rate_body_rad_s, &action));
            *sim.state()
        })
        .collect()
}

fn transformed(s: &Symmetry, b: &BodyState) -> BodyState {
    let w = s.matrix();
    let det = w.determinant();
    let target = default_target();
    let r = w * b.rotation() * w;
    BodyState {
        position_ned_m: target + w * (b.position_ned_m - target),
        velocity_ned_m_s: w * b.velocity_ned_m_s,
        attitude: UnitQuaternion::from_matrix(&r),
        // Body rate: a pseudo-vector in the (transformed) body frame.
        rate_body_rad_s: w * b.rate_body_rad_s * det,
        motor_thrust_n: s.to_real(&b.motor_thrust_n),
    }
}

#[test]
fn one_policy_flies_every_single_failure_as_the_mirror_image_of_the_canonical_one() {
    let airframe = Airframe::paper();
    let canonical = MotorHealth::ALL_WORKING.with_failed(Motor::M1);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    // Any policy will do: equivariance is a property of the mapping, not of training.
    let policy = Mlp::new(&[18, 16, 3], 0.5, &mut rng);
    let mut start = BodyState::hovering(default_target() + Vector3::new(0.3, -0.2, 0.1), 1.3);
    start.attitude = UnitQuaternion::from_euler_angles(0.2, -0.1, 0.4);
    start.rate_body_rad_s = Vector3::new(0.5, -0.3, 2.0);
    start.velocity_ned_m_s = Vector3::new(0.2, 0.1, -0.3);
    start.motor_thrust_n[0] = 0.0;
    let canon_map = ActionMap::for_case(&airframe, canonical, canonical, 2.25).unwrap();
    let reference = fly(&airframe, &canon_map, &policy, start, 150);
    for failed in [Motor::M2, Motor::M3, Motor::M4] {
        let health = MotorHealth::ALL_WORKING.with_failed(failed);
        let s = Symmetry::to_canonical(health, canonical).unwrap();
        let map = ActionMap::for_case(&airframe, health, canonical, 2.25).unwrap();
        // The real start is the canonical start seen through the symmetry (W is its own inverse).
        let got = fly(&airframe, &map, &policy, transformed(&s, &start), 150);
        for (k, (a, b)) in reference.iter().zip(&got).enumerate() {
            let back = transformed(&s, b);
            let dp = (back.position_ned_m - a.position_ned_m).norm();
            let dw = (back.rate_body_rad_s - a.rate_body_rad_s).norm();
            assert!(dp < 1e-4 && dw < 1e-3, "{failed} step {k}: dp {dp} dw {dw}");
        }
        // It really flew somewhere: the check is not vacuous.
        assert!((reference[149].position_ned_m - start.position_ned_m).norm() > 0.05);
    }
}
