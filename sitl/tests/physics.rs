//! The physics, checked against what Newton and Euler say must happen.

use nalgebra::{UnitQuaternion, Vector3};
use propguard_core::frame::GRAVITY_M_S2;
use propguard_core::motors::Motor;
use propguard_core::Airframe;
use propguard_sitl::disturbance::{SensorNoise, WindConfig};
use propguard_sitl::{BatchSim, BodyState, Contact, Failure, Sim, SimConfig};

fn hover_command(a: &Airframe) -> [f64; 4] {
    [a.hover_thrust_per_motor_n() / a.motor_max_thrust_n; 4]
}

fn hovering_sim(a: Airframe, altitude_m: f64) -> Sim {
    let mut sim = Sim::new(SimConfig::new(a.clone())).unwrap();
    sim.set_state(BodyState::hovering(
        Vector3::new(0.0, 0.0, -altitude_m),
        a.hover_thrust_per_motor_n(),
    ));
    sim
}

#[test]
fn hover_equilibrium_is_m_g_over_4_per_motor() {
    let a = Airframe::paper();
    assert!((a.hover_thrust_per_motor_n() - 0.4 * GRAVITY_M_S2 / 4.0).abs() < 1e-12);
    let mut sim = hovering_sim(a.clone(), 5.0);
    for _ in 0..500 {
        sim.step(&hover_command(&a));
    }
    let s = sim.state();
    assert!(
        (s.position_ned_m - Vector3::new(0.0, 0.0, -5.0)).norm() < 1e-9,
        "{:?}",
        s.position_ned_m
    );
    assert!(s.rate_body_rad_s.norm() < 1e-12);
    // 10 % less thrust than m·g/4 and the vehicle sinks.
    let mut sim = hovering_sim(a.clone(), 5.0);
    for _ in 0..100 {
        sim.step(&hover_command(&a).map(|c| c * 0.9));
    }
    assert!(sim.state().velocity_ned_m_s.z > 0.05);
}

#[test]
fn free_fall_without_drag_follows_half_g_t_squared_and_conserves_energy() {
    let mut a = Airframe::paper();
    a.linear_drag_n_s_m = 0.0;
    let mut sim = Sim::new(SimConfig::new(a.clone())).unwrap();
    sim.set_state(BodyState::hovering(Vector3::new(0.0, 0.0, -100.0), 0.0));
    for _ in 0..200 {
        sim.step(&[0.0; 4]);
    }
    let t = sim.time_s();
    let s = sim.state();
    let fallen = s.position_ned_m.z + 100.0;
    assert!(
        (fallen - 0.5 * GRAVITY_M_S2 * t * t).abs() < 0.03 * fallen,
        "{fallen} m in {t} s"
    );
    assert!((s.velocity_ned_m_s.z - GRAVITY_M_S2 * t).abs() < 1e-9);
    // Potential energy lost equals kinetic energy gained (to the integrator's order).
    let ke = 0.5 * a.mass_kg * s.velocity_ned_m_s.norm_squared();
    let pe = a.mass_kg * GRAVITY_M_S2 * fallen;
    assert!((ke - pe).abs() < 0.01 * pe, "ke {ke} pe {pe}");
}

#[test]
fn linear_drag_approaches_terminal_velocity() {
    let a = Airframe::paper();
    let terminal = a.mass_kg * GRAVITY_M_S2 / a.linear_drag_n_s_m;
    let mut sim = Sim::new(SimConfig::new(a.clone())).unwrap();
    sim.set_state(BodyState::hovering(Vector3::new(0.0, 0.0, -1e5), 0.0));
    for _ in 0..(100 * 60) {
        sim.step(&[0.0; 4]);
    }
    let vz = sim.state().velocity_ned_m_s.z;
    assert!((vz - terminal).abs() < 0.01 * terminal, "{vz} vs {terminal}");
}

#[test]
fn spin_down_follows_rotational_drag_time_constant() {
    let a = Airframe::paper();
    let mut sim = Sim::new(SimConfig::new(a.clone())).unwrap();
    let mut s = BodyState::hovering(Vector3::new(0.0, 0.0, -1e4), 0.0);
    s.rate_body_rad_s = Vector3::new(0.0, 0.0, 10.0);
    sim.set_state(s);
    for _ in 0..100 {
        sim.step(&[0.0; 4]);
    }
    let expected = 10.0 * (-a.rotational_drag_n_m_s_rad / a.inertia_kg_m2[2] * sim.time_s()).exp();
    let r = sim.state().rate_body_rad_s.z;
    assert!((r - expected).abs() < 1e-3 * expected, "{r} vs {expected}");
}

#[test]
fn tumbling_without_drag_conserves_angular_momentum_and_energy() {
    let mut a = Airframe::paper();
    a.rotational_drag_n_m_s_rad = 0.0;
    a.inertia_kg_m2 = [7e-3, 9e-3, 12e-3];
    let inertia = Vector3::from(a.inertia_kg_m2);
    let mut sim = Sim::new(SimConfig {
        physics_hz: 2000,
        ..SimConfig::new(a)
    })
    .unwrap();
    let mut s = BodyState::hovering(Vector3::new(0.0, 0.0, -1e4), 0.0);
    s.rate_body_rad_s = Vector3::new(3.0, 0.5, 2.0);
    sim.set_state(s);
    let momentum = |s: &BodyState| s.attitude * inertia.component_mul(&s.rate_body_rad_s);
    let energy = |s: &BodyState| 0.5 * s.rate_body_rad_s.dot(&inertia.component_mul(&s.rate_body_rad_s));
    let (l0, e0) = (momentum(sim.state()), energy(sim.state()));
    for _ in 0..200 {
        sim.step(&[0.0; 4]);
    }
    let (l1, e1) = (momentum(sim.state()), energy(sim.state()));
    assert!((l1 - l0).norm() < 0.01 * l0.norm(), "{l0:?} → {l1:?}");
    assert!((e1 - e0).abs() < 0.01 * e0, "{e0} → {e1}");
    // And it really tumbled: the body rate changed direction.
    assert!((sim.state().rate_body_rad_s - s.rate_body_rad_s).norm() > 0.1);
}

#[test]
fn ccw_motors_yaw_the_vehicle_clockwise_seen_from_above() {
    let a = Airframe::paper();
    let mut sim = hovering_sim(a.clone(), 50.0);
    let h = hover_command(&a)[0];
    // M1, M2 spin CCW: more thrust there yaws the body +z (FRD), nose right.
    let cmd = [h * 1.2, h * 1.2, h * 0.8, h * 0.8];
    for _ in 0..50 {
        sim.step(&cmd);
    }
    let s = sim.state();
    assert!(s.rate_body_rad_s.z > 0.1, "{:?}", s.rate_body_rad_s);
    assert!(s.rate_body_rad_s.x.abs() < 1e-6 && s.rate_body_rad_s.y.abs() < 1e-6);
}

#[test]
fn front_motors_pitch_the_nose_up_and_right_motors_roll_left() {
    let a = Airframe::paper();
    let h = hover_command(&a)[0];
    let mut sim = hovering_sim(a.clone(), 50.0);
    // M1 front-right and M3 front-left.
    for _ in 0..10 {
        sim.step(&[h * 1.1, h * 0.9, h * 1.1, h * 0.9]);
    }
    assert!(sim.state().rate_body_rad_s.y > 0.0);
    let mut sim = hovering_sim(a.clone(), 50.0);
    // M1 front-right and M4 rear-right.
    for _ in 0..10 {
        sim.step(&[h * 1.1, h * 0.9, h * 0.9, h * 1.1]);
    }
    assert!(sim.state().rate_body_rad_s.x < 0.0);
}

#[test]
fn unbalanced_rotor_momentum_precesses_a_rolling_body() {
    // Only the CCW rotors spin (angular momentum up, −z body); a roll rate then
    // makes a gyroscopic pitch torque −ω × h, which has +y... for ω = +x and h = −z:
    // −(x × −z) = −(+y) = −y. So the body pitches nose down.
    let mut a = Airframe::paper();
    a.rotational_drag_n_m_s_rad = 0.0;
    a.yaw_moment_coefficient_m = 1e-9;
    let run = |rotor_inertia_kg_m2: f64| {
        let mut a = a.clone();
        a.rotor_inertia_kg_m2 = rotor_inertia_kg_m2;
        let mut sim = Sim::new(SimConfig::new(a)).unwrap();
        let mut s = BodyState::hovering(Vector3::new(0.0, 0.0, -100.0), 0.0);
        s.motor_thrust_n = [1.0, 1.0, 0.0, 0.0];
        s.rate_body_rad_s = Vector3::new(1.0, 0.0, 0.0);
        sim.set_state(s);
        sim.physics_step(&[1.0 / 4.5, 1.0 / 4.5, 0.0, 0.0]);
        sim.state().rate_body_rad_s.y
    };
    let with = run(2.5e-5);
    let without = run(0.0);
    assert!(with < without - 1e-4, "with {with} without {without}");
}

#[test]
fn motor_lag_reaches_63_percent_after_one_time_constant() {
    let a = Airframe::paper();
    let mut sim = Sim::new(SimConfig {
        physics_hz: 1000,
        ..SimConfig::new(a.clone())
    })
    .unwrap();
    sim.set_state(BodyState::hovering(Vector3::new(0.0, 0.0, -100.0), 0.0));
    let steps = (a.motor_time_constant_s * 1000.0).round() as usize;
    for _ in 0..steps {
        sim.physics_step(&[1.0; 4]);
    }
    let f = sim.state().motor_thrust_n[0] / a.motor_max_thrust_n;
    assert!((f - (1.0 - (-1.0f64).exp())).abs() < 1e-9, "{f}");
    // And it never exceeds the limit however long it is asked for more.
    for _ in 0..1000 {
        sim.physics_step(&[5.0; 4]);
    }
    assert!(sim.produced_thrust_n().iter().all(|&t| t <= a.motor_max_thrust_n));
    // NaN is a stopped motor, never a raw number in the physics.
    for _ in 0..1000 {
        sim.physics_step(&[f64::NAN; 4]);
    }
    assert!(sim.produced_thrust_n().iter().all(|&t| t.is_finite() && t < 1e-6));
}

#[test]
fn a_failed_motor_makes_no_thrust_and_no_torque() {
    let a = Airframe::paper();
    let mut sim = hovering_sim(a.clone(), 50.0);
    sim.inject(Failure {
        t_s: 0.1,
        motor: Motor::M1,
        thrust_scale: 0.0,
    });
    let mut seen = None;
    for _ in 0..20 {
        seen = sim.step(&hover_command(&a)).or(seen);
    }
    assert_eq!(seen.map(|f| f.motor), Some(Motor::M1));
    assert_eq!(sim.produced_thrust_n()[0], 0.0);
    assert_eq!(sim.health().mask(), 0b1110);
    // Without M1 (front right, CCW) the other three roll right, pitch down and yaw left.
    let w = sim.state().rate_body_rad_s;
    assert!(w.x > 0.0 && w.y < 0.0 && w.z < 0.0, "{w:?}");
    // Partial loss keeps a fraction.
    let mut sim = hovering_sim(a.clone(), 50.0);
    sim.inject(Failure {
        t_s: 0.0,
        motor: Motor::M3,
        thrust_scale: 0.5,
    });
    sim.step(&hover_command(&a));
    let t = sim.produced_thrust_n();
    assert!((t[2] - 0.5 * t[0]).abs() < 1e-12);
}

#[test]
fn resting_on_the_ground_is_not_a_crash_and_dropping_from_5m_is() {
    let a = Airframe::paper();
    let mut sim = Sim::new(SimConfig::new(a.clone())).unwrap();
    for _ in 0..200 {
        sim.step(&[0.05; 4]);
    }
    assert_eq!(sim.contact(), Contact::Landed);
    assert_eq!(sim.state().position_ned_m, Vector3::zeros());

    let mut sim = hovering_sim(a.clone(), 5.0);
    for _ in 0..300 {
        sim.step(&[0.0; 4]);
    }
    match sim.contact() {
        Contact::Crashed { speed_m_s, t_s, .. } => {
            // Below the drag-free √(2gh) (drag and the motors' spin-down), well above a landing.
            let drag_free = (2.0 * GRAVITY_M_S2 * 5.0).sqrt();
            assert!(
                speed_m_s < drag_free && speed_m_s > 0.85 * drag_free,
                "{speed_m_s}"
            );
            assert!(t_s > 0.9 && t_s < 1.1, "{t_s}");
        }
        other => panic!("expected a crash, got {other:?}"),
    }
}

#[test]
fn a_slow_touchdown_lands_and_full_thrust_lifts_off_again() {
    let a = Airframe::paper();
    let mut sim = Sim::new(SimConfig::new(a.clone())).unwrap();
    let mut s = BodyState::hovering(Vector3::new(0.0, 0.0, -0.2), a.hover_thrust_per_motor_n());
    s.velocity_ned_m_s = Vector3::new(0.0, 0.0, 0.5);
    sim.set_state(s);
    for _ in 0..100 {
        sim.step(&hover_command(&a));
    }
    assert_eq!(sim.contact(), Contact::Landed);
    for _ in 0..50 {
        sim.step(&[0.5; 4]);
    }
    assert_eq!(sim.contact(), Contact::Airborne);
    assert!(sim.state().position_ned_m.z < -0.1);
}

fn noisy_windy_config(seed: u64) -> SimConfig {
    SimConfig {
        seed,
        noise: Some(SensorNoise::default()),
        wind: Some(WindConfig::default()),
        failures: vec![Failure {
            t_s: 0.37,
            motor: Motor::M2,
            thrust_scale: 0.2,
        }],
        ..SimConfig::new(Airframe::paper())
    }
}

fn fly(sim: &mut Sim, steps: usize) -> Vec<(BodyState, Vector3<f64>)> {
    let h = hover_command(sim.airframe())[0];
    (0..steps)
        .map(|k| {
            let wiggle = 0.05 * ((k as f64) * 0.1).sin();
            sim.step(&[h + wiggle, h - wiggle, h, h]);
            let m = sim.measure();
            (*sim.state(), m.position_ned_m)
        })
        .collect()
}

#[test]
fn the_same_seed_gives_the_same_trajectory() {
    let start = BodyState::hovering(Vector3::new(0.0, 0.0, -20.0), 1.0);
    let run = |seed| {
        let mut sim = Sim::new(noisy_windy_config(seed)).unwrap();
        sim.set_state(start);
        fly(&mut sim, 300)
    };
    assert_eq!(run(7), run(7));
    assert_ne!(run(7), run(8));
}

#[test]
fn batch_agrees_with_single_vehicle_bit_for_bit() {
    let config = noisy_windy_config(42);
    let n = 300; // more than one rayon task
    let mut batch = BatchSim::new(&config, n).unwrap();
    let start = |i: usize| {
        let mut s = BodyState::hovering(
            Vector3::new(i as f64, -(i as f64) * 0.5, -10.0 - i as f64 * 0.1),
            1.0,
        );
        s.attitude = UnitQuaternion::from_euler_angles(0.01 * i as f64, -0.02, 0.3);
        s.rate_body_rad_s = Vector3::new(0.1, 0.0, 0.01 * i as f64);
        s
    };
    let command = |i: usize, k: usize| {
        let x = 0.2 + 0.01 * (i % 7) as f64 + 0.02 * ((k + i) as f64 * 0.3).sin();
        [x, x + 0.01, x - 0.01, x]
    };
    for i in 0..n {
        batch.set_body(i, start(i));
    }
    let mut singles: Vec<Sim> = (0..n)
        .map(|i| {
            let mut s = Sim::new(SimConfig {
                seed: BatchSim::vehicle_seed(42, i),
                ..config.clone()
            })
            .unwrap();
            s.set_state(start(i));
            s
        })
        .collect();
    for k in 0..200 {
        let commands: Vec<[f64; 4]> = (0..n).map(|i| command(i, k)).collect();
        batch.step(&commands);
        for (i, sim) in singles.iter_mut().enumerate() {
            sim.step(&commands[i]);
        }
    }
    for (i, sim) in singles.iter_mut().enumerate() {
        assert_eq!(batch.body(i), *sim.state(), "vehicle {i}");
        assert_eq!(batch.contact[i], sim.contact());
        assert_eq!(batch.health(i), sim.health());
        assert_eq!(batch.measure(i), sim.measure(), "vehicle {i}");
    }
}

#[test]
fn bad_rates_are_rejected() {
    for (physics_hz, control_hz) in [(200, 100), (400, 0), (450, 100)] {
        let err = Sim::new(SimConfig {
            physics_hz,
            control_hz,
            ..SimConfig::new(Airframe::paper())
        });
        assert!(err.is_err(), "{physics_hz}/{control_hz}");
    }
}

#[test]
fn a_torque_free_body_spinning_off_its_principal_axes_changes_its_rates_only_when_coupled() {
    // Euler's equations without torque: I ω̇ = −ω × Iω. With Izz ≠ Ixx a body
    // spinning about z and x at once exchanges rate between x and y; without
    // the coupling (ArduPilot's SITL: ω̇ = τ / I) the rates never change.
    let mut a = Airframe::paper();
    a.rotational_drag_n_m_s_rad = 0.0;
    let run = |coupled: bool| {
        let mut a = a.clone();
        a.rigid_body_coupling = coupled;
        let mut sim = Sim::new(SimConfig::new(a)).unwrap();
        let mut s = BodyState::hovering(Vector3::new(0.0, 0.0, -100.0), 0.0);
        s.rate_body_rad_s = Vector3::new(1.0, 0.0, 10.0);
        sim.set_state(s);
        for _ in 0..10 {
            sim.physics_step(&[0.0; 4]);
        }
        sim.state().rate_body_rad_s
    };
    let (with, without) = (run(true), run(false));
    assert!(with.y.abs() > 0.05, "coupled: x rate turns into y rate: {with:?}");
    assert!(
        (without - Vector3::new(1.0, 0.0, 10.0)).norm() < 1e-12,
        "uncoupled: {without:?}"
    );
}

#[test]
fn a_command_reaches_the_motors_after_the_command_latency() {
    let mut a = Airframe::paper();
    a.command_latency_s = 0.01; // 4 physics steps at 400 Hz.
    let mut late = hovering_sim(a.clone(), 5.0);
    let mut prompt = hovering_sim(Airframe::paper(), 5.0);
    let hover = hover_command(&a);
    late.step(&hover);
    prompt.step(&hover);
    let full = [1.0; 4];
    late.physics_step(&full);
    prompt.physics_step(&full);
    // The prompt motors start to spin up at once; the late ones still hold hover.
    assert!(prompt.state().motor_thrust_n[0] > a.hover_thrust_per_motor_n() + 0.01);
    assert!((late.state().motor_thrust_n[0] - a.hover_thrust_per_motor_n()).abs() < 1e-12);
    for _ in 0..3 {
        late.physics_step(&full);
    }
    assert!((late.state().motor_thrust_n[0] - a.hover_thrust_per_motor_n()).abs() < 1e-12);
    late.physics_step(&full);
    assert!(late.state().motor_thrust_n[0] > a.hover_thrust_per_motor_n() + 0.01);
}

#[test]
fn a_weaker_motor_and_an_offset_centre_of_mass_tilt_a_vehicle_flown_with_equal_commands() {
    // M1 (front right) 5 % weak: it sinks, so the vehicle rolls right and pitches down.
    let mut a = Airframe::paper();
    a.motor_thrust_scale = [0.95, 1.0, 1.0, 1.0];
    let mut sim = hovering_sim(a.clone(), 5.0);
    for _ in 0..20 {
        sim.step(&hover_command(&a));
    }
    let w = sim.state().rate_body_rad_s;
    assert!(w.x > 0.01 && w.y < -0.01, "{w:?}");
    // The centre of mass 1 cm forward: the rear motors' arms are longer, the nose drops.
    let mut a = Airframe::paper();
    a.center_of_mass_offset_m = [0.01, 0.0];
    let mut sim = hovering_sim(a.clone(), 5.0);
    for _ in 0..20 {
        sim.step(&hover_command(&a));
    }
    let w = sim.state().rate_body_rad_s;
    assert!(w.y < -0.01 && w.x.abs() < 1e-9, "{w:?}");
}

#[test]
fn a_batch_vehicle_flies_its_own_airframe() {
    let a = Airframe::paper();
    let mut heavy = a.clone();
    heavy.mass_kg *= 1.2;
    let mut batch = BatchSim::new(&SimConfig::new(a.clone()), 2).unwrap();
    for i in 0..2 {
        batch.set_body(
            i,
            BodyState::hovering(Vector3::new(0.0, 0.0, -5.0), a.hover_thrust_per_motor_n()),
        );
    }
    batch.set_airframe(1, &heavy).unwrap();
    for _ in 0..50 {
        batch.step(&[hover_command(&a); 2]);
    }
    assert!(batch.velocity_ned_m_s[0].norm() < 1e-9);
    assert!(batch.velocity_ned_m_s[1].z > 0.1, "the heavier vehicle sinks");
    heavy.mass_kg = -1.0;
    assert!(batch.set_airframe(1, &heavy).is_err());
}
