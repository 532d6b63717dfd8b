//! In-flight identification of the residual model, in the daemon: the
//! vehicle's own inertia, motor lag and command delay, learnt from its
//! healthy flight, so that an airframe that differs from its preset still
//! gets fast and quiet detection (issue 8).
//!
//! The residual detector starts with the airframe's nominal model (or the
//! model saved by an earlier flight of this vehicle, see
//! [`SavedModel`]). Every tick's input is also given to a streaming
//! [`Identifier`], but only once it is `HOLD_BACK` ticks old and nothing
//! was confirmed meanwhile: the run-up of a fault (the ticks before its
//! verdict) never reaches the fit. Every `solve_every_s` of new airborne
//! data the identifier is solved; a model identified from more data than
//! the one in use replaces it ([`ResidualDetector::set_model`]: no warm-up,
//! no blind spot). The identified residual's standard deviation is never
//! taken below the nominal model's (the gyro-noise floor): a calm hover
//! would otherwise make a model too sure of itself for the next aggressive
//! manoeuvre. Identification stops at the first fault and after
//! `until_s` of data. Its cost: one motor-lag state and five normal
//! equations per candidate (lag, delay) pair and interval; the trainer's
//! grid (2.5 ms × 1.25 ms steps, 925 pairs) made a daemon tick 20× dearer
//! (`propguard bench`: 122 µs p50 against 6 µs), so the daemon's grid has
//! 5 ms × 2.5 ms steps (247 pairs).
//!
//! Yaw keeps its nominal coefficients (`IdentifyConfig::identify_yaw` off):
//! the motor lag, command delay, roll and pitch are identified, the yaw
//! axis is not. In closed loop the yaw
//! fit is biased (plain least squares: the autopilot's yaw commands answer
//! the same gyro noise that the fit sees, and the instrumental variables
//! that serve roll and pitch are too weak for the rotor spin-up term), and
//! a hover excites yaw little. In the gusty 90 s soak flight of
//! `tests/soak.rs`, with the nominal airframe as the truth, it identified
//! the yaw inertia 18 % low; that model then named a second, false failure
//! 70 ms after the first real one, when the three-motor vehicle spun up in
//! yaw, and the vehicle crashed on two motors. With nominal yaw the same
//! flight is named and recovered.

use std::collections::VecDeque;

use propguard_core::detect::identify::IdentifyError;
use propguard_core::detect::{
    Identified, Identifier, IdentifyConfig, ResidualInput, ResidualModel, VehicleTime,
};
use serde::{Deserialize, Serialize};

/// Ticks an input waits before it is identified from (0.5 s at 100 Hz):
/// longer than any detector's run-up to a verdict.
const HOLD_BACK: usize = 50;

/// When to solve and when to stop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IdentifySchedule {
    /// Solve after this much new airborne data (s of 100 Hz intervals).
    pub solve_every_s: f64,
    /// Stop identifying after this much data (s).
    pub until_s: f64,
}

/// The identification running beside the residual detector.
#[derive(Debug, Clone)]
pub struct InFlightIdentification {
    identifier: Identifier,
    nominal: ResidualModel,
    schedule: IdentifySchedule,
    held: VecDeque<(ResidualInput, VehicleTime)>,
    next_solve: u64,
    in_use_samples: u64,
    stopped: bool,
}

impl InFlightIdentification {
    /// Identify around `nominal`; `in_use` is the model the detector starts
    /// with if it came from an earlier identification (it is replaced only
    /// by one from more data).
    pub fn new(
        nominal: ResidualModel,
        schedule: IdentifySchedule,
        in_use: Option<&Identified>,
    ) -> Result<InFlightIdentification, IdentifyError> {
        let config = IdentifyConfig {
            lag_step_s: 0.005,
            delay_step_s: 0.0025,
            // Roll and pitch only: see the module doc on yaw.
            identify_yaw: false,
            ..IdentifyConfig::default()
        };
        let identifier = Identifier::new(nominal.clone(), config)?;
        let per_s = 100.0;
        Ok(InFlightIdentification {
            identifier,
            nominal,
            schedule,
            held: VecDeque::with_capacity(HOLD_BACK + 1),
            next_solve: config.min_samples.max((schedule.solve_every_s * per_s) as u64),
            in_use_samples: in_use.map_or(0, |i| i.samples),
            stopped: false,
        })
    }

    /// Whether it has stopped (a fault, or enough data).
    pub fn stopped(&self) -> bool {
        self.stopped
    }

    /// Intervals identified from so far.
    pub fn samples(&self) -> u64 {
        self.identifier.samples()
    }

    /// A fault was confirmed: what is held back is dropped, and nothing more is taken.
    pub fn stop(&mut self) {
        self.stopped = true;
        self.held.clear();
    }

    /// One tick's input. Returns a model to use from now on, when one was
    /// identified from more data than the one in use.
    pub fn push(&mut self, input: &ResidualInput, now: VehicleTime) -> Option<Identified> {
        if self.stopped {
            return None;
        }
        self.held.push_back((*input, now));
        if self.held.len() <= HOLD_BACK {
            return None;
        }
        let (old, at) = self.held.pop_front()?;
        self.identifier.push(&old, at);
        let samples = self.identifier.samples();
        if samples as f64 >= self.schedule.until_s * 100.0 {
            self.stopped = true;
        }
        if samples < self.next_solve && !self.stopped {
            return None;
        }
        self.next_solve = samples + (self.schedule.solve_every_s * 100.0).max(1.0) as u64;
        let mut identified = self.identifier.solve().ok()?;
        if identified.samples <= self.in_use_samples {
            return None;
        }
        let floor = self.nominal.residual_std_rad_s2;
        let std = &mut identified.model.residual_std_rad_s2;
        for a in 0..3 {
            std[a] = std[a].max(floor[a]);
        }
        identified.model.validate().ok()?;
        self.in_use_samples = identified.samples;
        Some(identified)
    }
}

/// What the daemon saves per vehicle: the identified model and the nominal
/// model it was identified around (a file of another airframe, or of other
/// settings, is not used).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SavedModel {
    /// Format tag.
    pub format: String,
    /// The airframe's name.
    pub airframe: String,
    /// The nominal model the identification started from.
    pub nominal: ResidualModel,
    /// The identification.
    pub identified: Identified,
}

/// The format tag of [`SavedModel`].
pub const SAVED_MODEL_FORMAT: &str = "propguard-identified-model-v1";

/// Why a saved model is not used.
#[derive(Debug, thiserror::Error)]
pub enum SavedModelError {
    /// Not JSON of the format.
    #[error("not a saved PropGuard model: {0}")]
    Parse(#[from] serde_json::Error),
    /// Another format version.
    #[error("format `{0}`, expected `{SAVED_MODEL_FORMAT}`")]
    Format(String),
    /// Identified around another nominal model.
    #[error("identified for airframe `{0}` with another nominal model (airframe or gyro noise changed)")]
    OtherNominal(String),
    /// The model has a bad number.
    #[error("bad model: {0}")]
    Model(String),
}

impl SavedModel {
    /// The file's JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// Read `text`, checked against the nominal model in use now.
    pub fn parse(text: &str, nominal: &ResidualModel) -> Result<SavedModel, SavedModelError> {
        let saved: SavedModel = serde_json::from_str(text)?;
        if saved.format != SAVED_MODEL_FORMAT {
            return Err(SavedModelError::Format(saved.format));
        }
        if &saved.nominal != nominal {
            return Err(SavedModelError::OtherNominal(saved.airframe));
        }
        saved
            .identified
            .model
            .validate()
            .map_err(|e| SavedModelError::Model(e.to_string()))?;
        Ok(saved)
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector3;
    use propguard_core::detect::{CommandSample, GyroSample};
    use propguard_core::Airframe;
    use propguard_sitl::disturbance::{SensorNoise, WindConfig};
    use propguard_sitl::fc::{Autopilot, PositionSetpoint};
    use propguard_sitl::{BodyState, Sim, SimConfig};

    use super::*;

    fn nominal() -> ResidualModel {
        ResidualModel::from_airframe(&Airframe::paper(), 0.02, 0.01)
    }

    /// Healthy flight of `truth` on the SITL physics (noise, gusts), flown by
    /// the built-in FC tuned for the paper airframe, a new setpoint within
    /// ±1.5 m every 2 s: the detector's input per 100 Hz tick.
    struct Flight {
        sim: Sim,
        ap: Autopilot,
        k: u64,
    }

    impl Flight {
        fn new(truth: &Airframe, seed: u64) -> Flight {
            let config = SimConfig {
                seed,
                noise: Some(SensorNoise::default()),
                wind: Some(WindConfig {
                    mean_ned_m_s: Vector3::new(1.0, 0.5, 0.0),
                    gust_std_m_s: 1.0,
                    gust_time_s: 1.0,
                }),
                ..SimConfig::new(truth.clone())
            };
            let mut sim = Sim::new(config).unwrap();
            let hover = Vector3::new(0.0, 0.0, -5.0);
            sim.set_state(BodyState::hovering(hover, truth.hover_thrust_per_motor_n()));
            let mut ap = Autopilot::new(&Airframe::paper(), 0.01);
            ap.engage_in_flight(PositionSetpoint {
                position_ned_m: hover,
                yaw_rad: 0.0,
            })
            .unwrap();
            Flight { sim, ap, k: 0 }
        }

        fn tick(&mut self) -> (ResidualInput, VehicleTime) {
            self.k += 1;
            if self.k.is_multiple_of(200) {
                let f = |j: u64| ((self.k / 200 * 7 + j) % 7) as f64 / 2.0 - 1.5;
                let target = Vector3::new(f(0), f(3), -5.0 + f(5) / 2.0);
                let _ = self.ap.set_position_target(PositionSetpoint {
                    position_ned_m: target,
                    yaw_rad: f(1) / 3.0,
                });
            }
            let m = self.sim.measure();
            let cmd = self.ap.update(&m, false);
            let t = VehicleTime::from_secs_f64(m.t_s);
            let input = ResidualInput {
                gyro: Some(GyroSample {
                    t,
                    rate_body_rad_s: m.rate_body_rad_s.into(),
                }),
                command: Some(CommandSample { t, command: cmd }),
                attitude: None,
                airborne: true,
            };
            self.sim.step(&cmd);
            (input, t)
        }
    }

    #[test]
    fn a_heavier_slower_vehicle_is_identified_from_held_back_flight() {
        let mut truth = Airframe::paper();
        truth.inertia_kg_m2 = truth.inertia_kg_m2.map(|i| i * 1.15);
        truth.motor_time_constant_s *= 1.5;
        let mut plant = Flight::new(&truth, 3);
        let schedule = IdentifySchedule {
            solve_every_s: 10.0,
            until_s: 90.0,
        };
        let mut id = InFlightIdentification::new(nominal(), schedule, None).unwrap();
        let mut models = vec![];
        for _ in 0..10_000 {
            let (input, now) = plant.tick();
            if let Some(m) = id.push(&input, now) {
                models.push(m);
            }
        }
        assert!(
            id.stopped(),
            "90 s of data should stop it: {} samples",
            id.samples()
        );
        for m in &models {
            eprintln!(
                "{} samples: lag {:.4} s, inertia {:?}",
                m.samples, m.lag_s, m.inertia_kg_m2
            );
        }
        assert!(models.len() >= 3, "solved {} times", models.len());
        assert!(models.windows(2).all(|w| w[1].samples > w[0].samples));
        let last = models.last().unwrap();
        for a in 0..2 {
            let err = last.inertia_kg_m2[a] / truth.inertia_kg_m2[a] - 1.0;
            assert!(err.abs() < 0.08, "axis {a}: {:?}", last.inertia_kg_m2);
        }
        assert_eq!(last.model.axes[2], nominal().axes[2], "yaw stays nominal");
        assert_eq!(last.inertia_kg_m2[2], nominal().inertia_kg_m2()[2]);
        assert!(
            (last.lag_s / truth.motor_time_constant_s - 1.0).abs() < 0.25,
            "lag {}",
            last.lag_s
        );
        let floor = nominal().residual_std_rad_s2;
        assert!((0..3).all(|a| last.model.residual_std_rad_s2[a] >= floor[a]));
    }

    #[test]
    fn held_back_ticks_are_dropped_at_a_fault_and_nothing_is_taken_after() {
        let mut plant = Flight::new(&Airframe::paper(), 4);
        let schedule = IdentifySchedule {
            solve_every_s: 10.0,
            until_s: 100.0,
        };
        let mut id = InFlightIdentification::new(nominal(), schedule, None).unwrap();
        for _ in 0..300 {
            let (input, now) = plant.tick();
            id.push(&input, now);
        }
        let before = id.samples();
        id.stop();
        for _ in 0..2000 {
            let (input, now) = plant.tick();
            assert!(id.push(&input, now).is_none());
        }
        assert_eq!(id.samples(), before);
        assert!(before > 0 && before < 300 - HOLD_BACK as u64 + 1);
    }

    #[test]
    fn a_model_from_less_data_than_the_one_in_use_is_not_taken() {
        let mut plant = Flight::new(&Airframe::paper(), 5);
        let schedule = IdentifySchedule {
            solve_every_s: 10.0,
            until_s: 30.0,
        };
        let mut first = InFlightIdentification::new(nominal(), schedule, None).unwrap();
        let mut saved = None;
        for _ in 0..4000 {
            let (input, now) = plant.tick();
            saved = first.push(&input, now).or(saved);
        }
        let saved = saved.expect("identified");
        let mut second = InFlightIdentification::new(nominal(), schedule, Some(&saved)).unwrap();
        let mut taken = vec![];
        for _ in 0..2500 {
            let (input, now) = plant.tick();
            taken.extend(second.push(&input, now));
        }
        assert!(
            taken.is_empty(),
            "{} s of data replaced {} s",
            taken.len(),
            saved.samples
        );
    }

    #[test]
    fn a_saved_model_reads_back_and_one_of_another_airframe_is_refused() {
        let mut plant = Flight::new(&Airframe::paper(), 6);
        let schedule = IdentifySchedule {
            solve_every_s: 10.0,
            until_s: 12.0,
        };
        let mut id = InFlightIdentification::new(nominal(), schedule, None).unwrap();
        let mut identified = None;
        for _ in 0..1500 {
            let (input, now) = plant.tick();
            identified = id.push(&input, now).or(identified);
        }
        let saved = SavedModel {
            format: SAVED_MODEL_FORMAT.into(),
            airframe: "paper".into(),
            nominal: nominal(),
            identified: identified.expect("identified"),
        };
        let text = saved.to_json();
        assert_eq!(SavedModel::parse(&text, &nominal()).unwrap(), saved);
        let other = ResidualModel::from_airframe(&Airframe::paper(), 0.03, 0.01);
        let err = SavedModel::parse(&text, &other).unwrap_err();
        assert!(err.to_string().contains("another nominal model"), "{err}");
        let err = SavedModel::parse("{\"format\": 3}", &nominal()).unwrap_err();
        assert!(err.to_string().contains("not a saved PropGuard model"), "{err}");
        let wrong = text.replace(SAVED_MODEL_FORMAT, "v0");
        assert!(matches!(
            SavedModel::parse(&wrong, &nominal()),
            Err(SavedModelError::Format(_))
        ));
    }
}
