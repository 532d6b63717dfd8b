//! Motor-failure detection: the one interface every PropGuard detector
//! implements, and the first detector behind it — a physics residual on motor
//! commands and gyro (issue 8). The LSTM detectors of the detector issue
//! implement the same [`Detector`] trait with their own `Input`.
//!
//! # Contract
//! - [`Detector::update`]`(&input, now) -> `[`Verdict`], once per telemetry tick
//!   (100 Hz), with `now` the *vehicle* time ([`VehicleTime`], MAVLink
//!   `time_usec` / `time_boot_ms`). Pure, synchronous, deterministic: no
//!   clock, no I/O, no allocation after construction; the same inputs give
//!   the same verdicts.
//! - A verdict names the stage ([`Stage::FourToThree`] watches four working
//!   motors for the loss of one; [`Stage::ThreeToTwo`] watches three for the
//!   loss of the motor opposite the first failure), the debounced [`Fault`]
//!   (latched once confirmed, until [`Detector::reset`] or a stage change),
//!   the leading hypothesis of the latest evaluation with its score and
//!   posterior probability, the time its score first exceeded the threshold,
//!   and the debounce state (ticks held / ticks required).
//! - Debounce: a fault is confirmed when the same motor leads with a score at
//!   or above the threshold for `ticks` consecutive evaluations
//!   ([`debounce`]). Thresholds and `ticks` are chosen on validation flights
//!   for zero false alarms (`propguard-train eval detection`), not by eye.
//!
//! # The residual detector
//! [`model`]: motor commands → first-order motor lag → thrust per motor →
//! torque ([`crate::Airframe::torque_per_thrust`]) → predicted angular
//! acceleration, with the rigid-body coupling and (optionally) rotor
//! momentum terms. [`align`]: command and gyro streams put on one vehicle
//! time line, tolerant to jitter, drops and different rates, with a report.
//! [`residual`]: the measured angular acceleration (gyro difference over one
//! tick) minus the predicted one, attributed by least squares over a short
//! sliding window to "healthy" or "motor k lost". [`identify`]: the model
//! identified from healthy flight (lag and command delay chosen by fit,
//! inertia and coupling by regularized least squares, all bounded).

pub mod agreement;
pub mod align;
pub mod debounce;
pub mod identify;
pub mod model;
pub mod residual;
mod verdict;
pub mod window;

#[cfg(test)]
mod testplant;

pub use align::{AlignConfig, AlignmentReport, CommandSample, GyroSample};
pub use debounce::{DebounceConfig, Debouncer};
pub use identify::{Identified, Identifier, IdentifyConfig, IdentifyError, PriorStd};
pub use model::{AxisModel, ModelUncertainty, ResidualModel};
pub use residual::{default_min_explained_share, Evidence, ResidualConfig, ResidualDetector, ResidualInput};
pub use verdict::{Fault, Stage, VehicleTime, Verdict};
pub use window::{FeatureLayout, WindowClassifier, WindowDetector, WindowEvidence, WindowInput};

/// A motor-failure detector: one [`Verdict`] per telemetry tick.
pub trait Detector {
    /// What the detector reads each tick.
    type Input;

    /// The stage being watched.
    fn stage(&self) -> Stage;

    /// Take this tick's input at vehicle time `now` and say what is known.
    fn update(&mut self, input: &Self::Input, now: VehicleTime) -> Verdict;

    /// Forget every window, run and latched fault; keep the model and the stage.
    fn reset(&mut self);
}
