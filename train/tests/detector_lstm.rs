//! The LSTM detector pipeline end to end at smoke size: dataset → training →
//! ONNX → read-back; the offline replay of `eval detection --detector lstm`
//! equals the online `WindowDetector`, and the daemon's `Lstm` wrapper of it,
//! tick by tick; references for
//! tests/python/test_onnx_models.py (ONNX Runtime) in `target/onnx-check/`.

use std::path::{Path, PathBuf};
use std::process::Command;

use propguard_core::detect::{
    CommandSample, DebounceConfig, Detector, FeatureLayout, ResidualInput, Stage, VehicleTime,
    WindowDetector, WindowInput,
};
use propguard_core::detector::{DetectorInput, FaultDetector, Lstm};
use propguard_core::observation::ObservationV1;
use propguard_train::detection::dataset::{self, Dataset};
use propguard_train::detection::flights::{FlightSpec, Pilot, StageKind};
use propguard_train::detection::learned;
use propguard_train::lstm::{LstmClassifier, LstmShape, OnlineClassifier};
use propguard_train::onnx::{detector_model, to_bytes, DetectorFile};
use rand::{Rng, SeedableRng};

fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../target/detector-test")
        .join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn check_dir() -> PathBuf {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/onnx-check");
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn small_dataset() -> Dataset {
    let scenario = learned::default_scenario(
        propguard_core::Airframe::paper(),
        StageKind::FourToThree,
        Pilot::Fc,
    );
    let specs: Vec<FlightSpec> = scenario.specs(77, 3, 60.0 / 3600.0);
    dataset::record(
        &scenario,
        &specs,
        FeatureLayout::V1Commands,
        "test",
        &indicatif::ProgressBar::hidden(),
    )
    .unwrap()
}

#[test]
fn smoke_training_writes_a_model_that_reads_back_and_a_learning_curve() {
    let dir = scratch("smoke");
    let bin = env!("CARGO_BIN_EXE_propguard-train");
    let ds = dir.join("ds.pgds");
    let out = Command::new(bin)
        .args([
            "detector",
            "dataset",
            "--stage",
            "4to3",
            "--regime",
            "fc",
            "--flights",
            "8",
        ])
        .args(["--healthy-flights", "2", "--seed", "5", "--quiet", "--out"])
        .arg(&ds)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let model = dir.join("det.onnx");
    let run = dir.join("run");
    let train = |extra: &[&str]| {
        Command::new(bin)
            .args(["detector", "train", "--steps", "20", "--hidden", "8,6", "--quiet"])
            .args(["--healthy-per-healthy-flight", "20", "--dataset"])
            .arg(&ds)
            .arg("--out")
            .arg(&model)
            .arg("--run-dir")
            .arg(&run)
            .args(extra)
            .output()
            .unwrap()
    };
    let out = train(&["--epochs", "1"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let out = train(&["--epochs", "2", "--resume"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stderr).contains("resuming after epoch 1"));
    let curve = std::fs::read_to_string(run.join("curve.csv")).unwrap();
    assert_eq!(curve.lines().count(), 3, "header + 2 epochs:\n{curve}");
    assert!(run.join("curve.png").exists() && run.join("calibration.json").exists());
    let file = DetectorFile::read(&model).unwrap();
    assert_eq!(file.steps, 20);
    assert_eq!(file.net.shape.hidden, vec![8, 6]);
    assert_eq!(file.meta("observation_layout"), Some("v1+motor_commands"));
    let t: f64 = file.meta("debounce_threshold").unwrap().parse().unwrap();
    assert!(t.is_finite() && t >= 0.5);
    // The calibration report lists each validation flight's healthy maxima for refitting the tail.
    let cal: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("calibration.json")).unwrap()).unwrap();
    let flights = cal["flights"].as_array().unwrap();
    assert!(!flights.is_empty(), "{cal}");
    assert_eq!(flights[0]["healthy_max"].as_array().unwrap().len(), 6);
    assert_eq!(cal["tail_rate_per_h"], 0.01);
    // … each named by its index in the dataset (every 5th flight validates) and its vehicle seed.
    let recorded = Dataset::load(&ds).unwrap();
    for (i, f) in flights.iter().enumerate() {
        let index = f["flight"].as_u64().unwrap() as usize;
        assert_eq!(index, 5 * i, "{f}");
        assert_eq!(
            f["seed"].as_u64(),
            Some(recorded.header.flights[index].seed),
            "{f}"
        );
    }
    // Fine-tuning from the model with mined hard negatives.
    let tuned = train(&[
        "--epochs",
        "1",
        "--no-calibration",
        "--init",
        model.to_str().unwrap(),
        "--hard-negatives",
        "12",
        "--mine-stride",
        "3",
    ]);
    assert!(
        tuned.status.success(),
        "{}",
        String::from_utf8_lossy(&tuned.stderr)
    );
    assert!(String::from_utf8_lossy(&tuned.stderr).contains("mined 12 hard negatives"));
    let mined: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("hard_negatives.json")).unwrap()).unwrap();
    assert_eq!(mined["windows"].as_array().unwrap().len(), 12, "{mined}");
    let out = train(&["--epochs", "1", "--hard-negatives", "5"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--hard-negatives needs --init"));
    let out = Command::new(bin)
        .args([
            "detector",
            "train",
            "--steps",
            "20",
            "--hidden",
            "8,4",
            "--quiet",
            "--dataset",
        ])
        .arg(&ds)
        .args(["--out", "x.onnx", "--run-dir"])
        .arg(&run)
        .arg("--init")
        .arg(&model)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("--init"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = train(&["--epochs", "2", "--tail-rate-per-h=-1"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--tail-rate-per-h"));

    // A bad dataset is a clear error, not a panic.
    std::fs::write(dir.join("bad.pgds"), b"garbage").unwrap();
    let out = Command::new(bin)
        .args(["detector", "train", "--out", "x.onnx", "--run-dir"])
        .arg(&run)
        .arg("--dataset")
        .arg(dir.join("bad.pgds"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("not a PropGuard dataset"));
}

#[test]
fn mined_hard_negatives_are_the_highest_scoring_healthy_windows_one_per_window_length() {
    let ds = small_dataset();
    let steps = 30;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let net = LstmClassifier::new(
        LstmShape {
            inputs: 22,
            hidden: vec![6, 5],
            classes: 5,
        },
        &mut rng,
    );
    let flights: Vec<usize> = (0..ds.header.flights.len()).collect();
    let n = 15;
    let hard = learned::mine_hard_negatives(&net, &ds, &flights, steps, n, 1, true).unwrap();
    assert_eq!(hard.len(), n);
    assert!(hard.windows(2).all(|p| p[0].1 >= p[1].1), "best first");
    for (w, score) in &hard {
        let f = w.flight as usize;
        let meta = &ds.header.flights[f];
        assert_eq!(w.label, 0);
        assert!(
            meta.fault_tick.is_none_or(|ft| (w.end as usize) < ft),
            "healthy window"
        );
        let ev = learned::flight_evidence(&net, &ds, f, steps).unwrap();
        let here = ev[w.end as usize].unwrap().score;
        assert!((here - score).abs() < 1e-9, "{here} vs {score}");
        // Nothing healthy in the flight beats the weakest one kept unless it lies
        // within a window length of a kept one.
        let weakest = hard.last().unwrap().1;
        let healthy_end = meta.fault_tick.unwrap_or(meta.ticks);
        for (e, v) in ev.iter().enumerate().take(healthy_end) {
            if let Some(v) = v {
                if v.score > weakest + 1e-9 {
                    assert!(
                        hard.iter().any(|(k, _)| k.flight == w.flight && (k.end as usize).abs_diff(e) < steps),
                        "flight {f} tick {e} scores {} above the list's weakest {weakest} but is not near a kept window",
                        v.score
                    );
                }
            }
        }
    }
    let mut ends: Vec<(u32, u32)> = hard.iter().map(|(w, _)| (w.flight, w.end)).collect();
    ends.sort();
    assert!(ends
        .windows(2)
        .all(|p| p[0].0 != p[1].0 || (p[1].1 - p[0].1) as usize >= steps));
}

#[test]
fn a_replayed_false_alarm_is_reported_with_its_time_motor_and_score() {
    let ds = small_dataset();
    let f = (0..ds.header.flights.len())
        .find(|&f| ds.header.flights[f].fault_tick.is_none())
        .expect("a healthy flight");
    let ticks = ds.header.flights[f].ticks;
    let quiet = propguard_core::detect::WindowEvidence {
        candidate: propguard_core::motors::Motor::M1,
        score: -5.0,
        probability: 0.01,
    };
    let mut ev = vec![Some(quiet); ticks];
    for e in &mut ev[3000..3004] {
        *e = Some(propguard_core::detect::WindowEvidence {
            candidate: propguard_core::motors::Motor::M3,
            score: 9.0,
            probability: 0.99,
        });
    }
    let debounce = DebounceConfig {
        threshold: 5.0,
        ticks: 2,
    };
    let s = learned::score(&ds, f, &ev, debounce).unwrap();
    // Held two ticks from tick 3000: confirmed at 3001, one episode.
    assert_eq!(s.false_alarms(), 1);
    assert_eq!(s.alarms.len(), 1);
    let a = s.alarms[0];
    assert_eq!((a.motor, a.score), (3, Some(9.0)));
    assert!((a.t_s - 30.01).abs() < 1e-9, "{a:?}");
}

#[test]
fn dataset_file_round_trips_and_labels_follow_the_fault() {
    let ds = small_dataset();
    let dir = scratch("roundtrip");
    ds.save(&dir.join("d.pgds")).unwrap();
    let back = Dataset::load(&dir.join("d.pgds")).unwrap();
    assert_eq!(back.header, ds.header);
    assert_eq!(back.features, ds.features);
    let (f, meta) = ds
        .header
        .flights
        .iter()
        .enumerate()
        .find(|(_, m)| m.fault_tick.is_some())
        .unwrap();
    let ft = meta.fault_tick.unwrap();
    assert_eq!(ds.label(f, ft - 1), 0);
    assert_eq!(ds.label(f, ft), meta.motor.unwrap());
}

#[test]
fn offline_replay_equals_the_online_detector_tick_by_tick() {
    let ds = small_dataset();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    let shape = LstmShape {
        inputs: 22,
        hidden: vec![8, 6],
        classes: 5,
    };
    let mut net = LstmClassifier::new(shape, &mut rng);
    for v in net.params.iter_mut() {
        *v *= 3.0; // random but decisive weights: the evidence varies a lot between ticks
    }
    let steps = 15;
    for (f, meta) in ds.header.flights.iter().enumerate() {
        let offline = learned::flight_evidence(&net, &ds, f, steps).unwrap();
        let scores: Vec<f64> = offline.iter().flatten().map(|e| e.score).collect();
        let mut sorted = scores.clone();
        sorted.sort_by(f64::total_cmp);
        let threshold = sorted[sorted.len() * 9 / 10];
        let debounce = DebounceConfig { threshold, ticks: 2 };
        let window_detector = || {
            WindowDetector::new(
                OnlineClassifier::new(net.clone(), steps),
                FeatureLayout::V1Commands,
                steps,
                0.01,
                Stage::FourToThree,
                debounce,
            )
            .unwrap()
        };
        let mut online = window_detector();
        // The daemon's wrapper of it, fed as the supervisor feeds it.
        let mut wrapped = Lstm::new(window_detector(), None);
        let mut online_alarm = false;
        let mut first_alarm = None;
        let mut online_detection = None;
        for k in 0..meta.ticks {
            let row = &ds.features[f][k * 22..(k + 1) * 22];
            let mut o = [0.0; 18];
            for (a, b) in o.iter_mut().zip(row) {
                *a = f64::from(*b);
            }
            let command = [row[18], row[19], row[20], row[21]].map(f64::from);
            let input = WindowInput {
                observation: Some(ObservationV1(o)),
                command,
                airborne: meta.is_airborne(k),
            };
            let t = VehicleTime::from_secs_f64(k as f64 * 0.01);
            let v = online.update(&input, t);
            let daemon = DetectorInput {
                residual: ResidualInput {
                    gyro: None,
                    command: Some(CommandSample { t, command }),
                    attitude: None,
                    airborne: meta.is_airborne(k),
                },
                observation: Some(ObservationV1(o)),
            };
            assert_eq!(
                wrapped.update(&daemon, t),
                v,
                "flight {f} tick {k}: the daemon's wrapper"
            );
            match (online.last_evidence(), offline[k]) {
                (None, None) => {}
                (Some(a), Some(b)) => {
                    assert_eq!(a.candidate, b.candidate, "flight {f} tick {k}");
                    assert!(
                        (a.score - b.score).abs() < 1e-4,
                        "flight {f} tick {k}: {} vs {}",
                        a.score,
                        b.score
                    );
                }
                (a, b) => panic!("flight {f} tick {k}: online {a:?} offline {b:?}"),
            }
            if let (Some(m), Some(at)) = (v.fault.motor(), v.confirmed_at) {
                match meta.fault_t_s {
                    Some(ft) if at.as_secs_f64() >= ft - 1e-9 => {
                        online_detection.get_or_insert((m, at.as_secs_f64() - ft));
                    }
                    _ => {
                        online_alarm = true;
                        first_alarm.get_or_insert((m, at.as_secs_f64()));
                    }
                }
            }
        }
        // The replay resets only the debounce after a false alarm; compare up to the first.
        let s = learned::score(&ds, f, &offline, debounce).unwrap();
        assert_eq!(s.false_alarms() > 0, online_alarm, "flight {f}");
        assert_eq!(s.alarms.len(), s.false_alarms(), "flight {f}");
        if let Some((m, at)) = first_alarm {
            // The first alarm is reported as the online detector raised it.
            let a = s.alarms[0];
            assert_eq!(a.motor, m.number(), "flight {f}");
            assert!((a.t_s - at).abs() < 1e-6, "flight {f}: {} vs {at}", a.t_s);
            assert!(a.score.unwrap() >= debounce.threshold, "flight {f}: {a:?}");
        }
        if !online_alarm {
            if let (Some((_, found)), Some((m, l))) = (s.failure, online_detection) {
                let (fm, fl) = found.expect("offline detected too");
                assert_eq!(fm, m);
                assert!((fl - l).abs() < 1e-6, "{fl} vs {l}");
            }
        }
        assert!(scores.len() > 100);
    }
}

#[test]
fn exported_detector_reads_back_exactly_and_leaves_onnx_runtime_references() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    for (name, shape, steps) in [
        (
            "smoke_detector_4to3",
            LstmShape {
                inputs: 22,
                hidden: vec![12, 8],
                classes: 5,
            },
            30,
        ),
        (
            "smoke_detector_3to2",
            LstmShape {
                inputs: 18,
                hidden: vec![10, 4],
                classes: 2,
            },
            40,
        ),
    ] {
        let mut net = LstmClassifier::new(shape, &mut rng);
        net.input_mean = (0..net.shape.inputs).map(|_| rng.gen_range(-0.5..0.5)).collect();
        net.input_std = (0..net.shape.inputs).map(|_| rng.gen_range(0.3..2.0)).collect();
        let meta = vec![
            ("kind".to_string(), "detector".to_string()),
            ("window_steps".to_string(), steps.to_string()),
        ];
        let dir = check_dir();
        let path = dir.join(format!("{name}.onnx"));
        std::fs::write(&path, to_bytes(&detector_model(&net, steps, &meta)).unwrap()).unwrap();
        let back = DetectorFile::read(&path).unwrap();
        assert_eq!(back.net, net);
        write_detector_reference(&dir, name, &path, &net, steps, &mut rng);
    }
    // The committed detectors, read back, against ONNX Runtime in Python.
    for stage in ["4to3", "3to2"] {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../onnx/detector_{stage}.onnx"));
        if !path.exists() {
            eprintln!("{}: not committed yet", path.display());
            continue;
        }
        let file = DetectorFile::read(&path).unwrap();
        write_detector_reference(
            &check_dir(),
            &format!("detector_{stage}"),
            &path,
            &file.net,
            file.steps,
            &mut rng,
        );
    }
}

fn write_detector_reference(
    dir: &Path,
    name: &str,
    model: &Path,
    net: &LstmClassifier,
    steps: usize,
    rng: &mut impl Rng,
) {
    let rows = 6;
    let width = net.shape.inputs;
    // Row-major [N][T][F] as the ONNX input; scaled like real features.
    let window: Vec<f32> = (0..rows * steps * width)
        .map(|_| rng.gen_range(-1.5..1.5))
        .collect();
    let mut time_major = vec![0.0; window.len()];
    for n in 0..rows {
        for t in 0..steps {
            let src = (n * steps + t) * width;
            let dst = (t * rows + n) * width;
            time_major[dst..dst + width].copy_from_slice(&window[src..src + width]);
        }
    }
    let logits = net.logits_batch(&time_major, rows, steps);
    let json = serde_json::json!({
        "kind": "detector",
        "model": model.canonicalize().unwrap(),
        "window": window,
        "rows": rows,
        "steps": steps,
        "features": width,
        "classes": net.shape.classes,
        "expected_logits": logits,
        "tolerance": 1e-5,
    });
    std::fs::write(dir.join(format!("{name}.json")), json.to_string()).unwrap();
}
