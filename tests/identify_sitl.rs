//! In-flight identification through MAVLink: the SITL flies a vehicle with
//! 15 % more inertia and 50 % slower motors than the `paper` airframe the
//! daemon is configured with. A first, healthy flight identifies the
//! residual model and saves it (`[identify] file`); a second daemon reads
//! it at start and names a motor failure with it.

mod common;
#[path = "common/flight.rs"]
mod flight;

use std::time::Duration;

use flight::{daemon_with, faults, setpoint, sitl_of, take_off, vehicle_time};
use propguard::config::DetectorKind;
use propguard::RunReport;
use propguard_core::motors::Motor;
use propguard_core::Airframe;
use propguard_sitl::Failure;

const SPEED: f64 = 4.0;

fn truth() -> Airframe {
    let mut a = Airframe::paper();
    a.inertia_kg_m2 = a.inertia_kg_m2.map(|i| i * 1.15);
    a.motor_time_constant_s = 0.045;
    a
}

/// Fly `duration_s` of vehicle time with a setpoint within ±1.5 m every 3 s.
fn fly(model_file: &std::path::Path, duration_s: f64, failures: Vec<Failure>, seed: u64) -> RunReport {
    let server = sitl_of(
        truth(),
        seed,
        SPEED,
        Some(Duration::from_millis(1000)),
        duration_s,
        failures,
    );
    let path = model_file.to_path_buf();
    let (token, handle) = daemon_with(server.local_addr(), DetectorKind::Residual, move |f| {
        f.identify.file = Some(path);
        f.identify.solve_every_s = 10.0;
    });
    let gcs_addr = server.local_addrs()[1];
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let mut gcs = take_off(gcs_addr).await;
        let deadline = tokio::time::Instant::now() + Duration::from_secs_f64(duration_s / SPEED * 4.0 + 30.0);
        let mut next_s = 8.0;
        let mut k = 0u32;
        while !server.is_finished() && tokio::time::Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(100)).await;
            let Some(t) = vehicle_time(&mut gcs).await else {
                continue;
            };
            if t >= next_s {
                k += 1;
                let f = |j: u32| ((k * 5 + j) % 7) as f32 / 2.0 - 1.5;
                for _ in 0..3 {
                    let _ = gcs.send(&setpoint(f(0), f(3), -5.0 + f(5) / 3.0)).await;
                }
                next_s += 3.0;
            }
        }
    });
    let _ = server.stop();
    token.cancel();
    handle.join().expect("daemon thread")
}

#[test]
fn a_vehicle_unlike_its_preset_is_identified_saved_and_detected_with_its_own_model() {
    if !common::ort_dylib_set() {
        return;
    }
    let dir = std::env::temp_dir().join(format!("propguard-identify-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("vehicle.json");
    let _ = std::fs::remove_file(&file);

    let healthy = fly(&file, 45.0, Vec::new(), 21);
    assert!(
        healthy.events.is_empty(),
        "healthy flight took over: {:?}",
        healthy.events
    );
    let identified = healthy.identified.expect("a model identified in 45 s");
    let text = std::fs::read_to_string(&file).expect("the model was saved");
    assert!(text.contains("propguard-identified-model-v1"), "{text}");
    let truth = truth();
    let nominal = Airframe::paper();
    eprintln!(
        "identified from {} intervals: inertia {:?} (truth {:?}, preset {:?}), lag {} s (truth {}, preset {})",
        identified.samples,
        identified.inertia_kg_m2,
        truth.inertia_kg_m2,
        nominal.inertia_kg_m2,
        identified.lag_s,
        truth.motor_time_constant_s,
        nominal.motor_time_constant_s
    );
    for a in 0..2 {
        let err = (identified.inertia_kg_m2[a] / truth.inertia_kg_m2[a] - 1.0).abs();
        assert!(err < 0.10, "axis {a}: {:?}", identified.inertia_kg_m2);
    }
    assert!(
        identified.lag_s > nominal.motor_time_constant_s,
        "the slower motors should show: lag {} s",
        identified.lag_s
    );

    // A second flight starts with the saved model and names a failure with it.
    let failure = Failure {
        t_s: 15.0,
        motor: Motor::M2,
        thrust_scale: 0.0,
    };
    let failed = fly(&file, 20.0, vec![failure], 22);
    let named = faults(&failed);
    eprintln!("second flight: {named:?}");
    assert_eq!(named.first().map(|n| n.1), Some(Motor::M2), "{:?}", failed.events);
    let latency = named[0].0 - 15.0;
    assert!((0.0..0.1).contains(&latency), "latency {latency} s");
    // 15 s of data are less than the saved model's: it stays in use.
    assert!(failed.identified.is_none(), "{:?}", failed.identified);
    let _ = std::fs::remove_dir_all(&dir);
}
