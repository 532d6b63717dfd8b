//! The daemon's view of a fault detector: one object-safe trait, so the
//! supervisor can hold the residual detector today and the LSTM detectors
//! (or a fusion) later without knowing which.

use propguard_core::detect::residual::ResidualError;
use propguard_core::detect::{
    Detector, ResidualConfig, ResidualDetector, ResidualInput, ResidualModel, Stage, VehicleTime, Verdict,
};
use propguard_core::motors::Motor;
use propguard_core::observation::ObservationV1;
use propguard_core::Airframe;

/// What every detector may read in one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectorInput {
    /// Gyro, motor outputs, attitude and airborne flag (the residual detector's input).
    pub residual: ResidualInput,
    /// The assembled observation, when the state is fresh (for learned detectors).
    pub observation: Option<ObservationV1>,
}

/// A motor-failure detector: `update(input, now) -> Verdict` once per tick on vehicle time.
pub trait FaultDetector: Send + std::fmt::Debug {
    /// Name for logs.
    fn name(&self) -> &'static str;
    /// The stage watched.
    fn stage(&self) -> Stage;
    /// One tick.
    fn update(&mut self, input: &DetectorInput, now: VehicleTime) -> Verdict;
    /// `first_failed` is lost: watch for its opposite from now on.
    fn enter_three_to_two(&mut self, first_failed: Motor);
}

/// The physics-residual detector of `propguard_core::detect`.
#[derive(Debug)]
pub struct Residual(ResidualDetector);

impl Residual {
    /// The nominal model of `airframe` with a threshold and debounce.
    pub fn new(
        airframe: &Airframe,
        gyro_noise_rad_s: f64,
        threshold: f64,
        ticks: u32,
    ) -> Result<Residual, ResidualError> {
        let model = ResidualModel::from_airframe(airframe, gyro_noise_rad_s, 0.01);
        let mut config = ResidualConfig::default();
        config.debounce.threshold = threshold;
        config.debounce.ticks = ticks;
        Ok(Residual(ResidualDetector::new(
            model,
            config,
            Stage::FourToThree,
        )?))
    }
}

impl FaultDetector for Residual {
    fn name(&self) -> &'static str {
        "residual"
    }

    fn stage(&self) -> Stage {
        self.0.stage()
    }

    fn update(&mut self, input: &DetectorInput, now: VehicleTime) -> Verdict {
        self.0.update(&input.residual, now)
    }

    fn enter_three_to_two(&mut self, first_failed: Motor) {
        self.0.enter_three_to_two(first_failed);
    }
}
