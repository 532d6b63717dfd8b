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

use crate::detect::identify::IdentifyError;
use crate::detect::{Identified, Identifier, IdentifyConfig, ResidualInput, ResidualModel, VehicleTime};
use serde::{Deserialize, Serialize};

/// Ticks an input waits before it is identified from (0.5 s at 100 Hz):
/// longer than any detector's run-up to a verdict.
pub const HOLD_BACK: usize = 50;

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
        let in_use_samples = in_use.map_or(0, |i| i.samples);
        Ok(InFlightIdentification {
            identifier,
            nominal,
            schedule,
            held: VecDeque::with_capacity(HOLD_BACK + 1),
            next_solve: config.min_samples.max((schedule.solve_every_s * per_s) as u64),
            in_use_samples,
            // A model in use from `until_s` of data or more is never
            // replaced: nothing to identify (a saved model's later flights).
            stopped: in_use_samples as f64 >= schedule.until_s * per_s,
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
    use super::*;
    use crate::Airframe;

    fn saved(samples: u64) -> Identified {
        let model = crate::detector::nominal_model(&Airframe::paper(), 0.02);
        Identified {
            model,
            samples,
            lag_s: 0.03,
            delay_s: 0.0,
            inertia_kg_m2: Airframe::paper().inertia_kg_m2,
            fit_rms_rad_s2: [0.0; 3],
            nominal_rms_rad_s2: None,
            clamped: Vec::new(),
            at_grid_edge: false,
        }
    }

    #[test]
    fn a_saved_model_from_more_data_than_the_schedule_takes_stops_the_identification_at_once() {
        let nominal = crate::detector::nominal_model(&Airframe::paper(), 0.02);
        let schedule = crate::detector::SHIPPED_IDENTIFY;
        let full = (schedule.until_s * 100.0) as u64;
        let id = |s: Option<u64>| {
            InFlightIdentification::new(nominal.clone(), schedule, s.map(saved).as_ref())
                .unwrap()
                .stopped()
        };
        assert!(!id(None));
        assert!(
            !id(Some(full - 1)),
            "a model from less data can still be replaced"
        );
        assert!(id(Some(full)));
    }
}
