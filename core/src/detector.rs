//! The daemon's view of a fault detector: one object-safe trait, so the
//! supervisor can hold the residual detector today and the LSTM detectors
//! (or a fusion) later without knowing which.

use crate::detect::residual::ResidualError;
use crate::detect::{
    AlignmentReport, Detector, Evidence, Identified, ModelUncertainty, ResidualConfig, ResidualDetector,
    ResidualInput, ResidualModel, Stage, VehicleTime, Verdict, WindowClassifier, WindowDetector, WindowInput,
};

use crate::identification::{IdentifySchedule, InFlightIdentification};
use crate::motors::{Motor, MOTOR_COUNT};
use crate::observation::ObservationV1;
use crate::Airframe;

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
    /// A residual model identified in flight and now in use, once (for the
    /// daemon to log and save); `None` for detectors that identify nothing.
    fn take_identified(&mut self) -> Option<Identified> {
        None
    }
    /// The verdicts of the detectors this one fuses, at its last update, by
    /// name (`fused`: the residual's and the LSTM's); none for a single
    /// detector, whose verdict is its own.
    fn parts(&self) -> [Option<(&'static str, Verdict)>; 2] {
        [None, None]
    }
    /// Times a learned detector's window started over on a gap in its rows
    /// (telemetry lost, or a daemon that fell behind and skipped samples);
    /// 0 for detectors without a window.
    fn window_restarts(&self) -> u64 {
        0
    }
}

/// The sample period the residual detector and its in-flight identification
/// are built for (s): their windows, hold-back and lag grids count ticks of
/// 100 Hz telemetry, so the daemon refuses another stream rate for them.
pub const RESIDUAL_PERIOD_S: f64 = 0.01;

/// The nominal residual model of `airframe` for telemetry at [`RESIDUAL_PERIOD_S`].
pub fn nominal_model(airframe: &Airframe, gyro_noise_rad_s: f64) -> ResidualModel {
    ResidualModel::from_airframe(airframe, gyro_noise_rad_s, RESIDUAL_PERIOD_S)
}

/// The daemon's shipped identification schedule (`[identify]`).
pub const SHIPPED_IDENTIFY: IdentifySchedule = IdentifySchedule {
    solve_every_s: 20.0,
    until_s: 300.0,
};

/// How the daemon builds its residual detector (`supervisor.residual_*`,
/// `supervisor.gyro_noise_rad_s`, `[identify]`); [`ResidualSettings::SHIPPED`]
/// are the shipped defaults, which every in-process evaluation of the
/// daemon's detection flies unchanged.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ResidualSettings {
    /// Debounce threshold on the evidence.
    pub threshold: f64,
    /// Debounce ticks.
    pub ticks: u32,
    /// Gyro noise of the model (rad/s).
    pub gyro_noise_rad_s: f64,
    /// In-flight identification (`None`: the nominal model only).
    pub identify: Option<IdentifySchedule>,
    /// How wrong the model may be besides the gyro noise.
    pub uncertainty: ModelUncertainty,
    /// Share of the residual a lost motor must explain
    /// ([`ResidualConfig::min_explained_share`]).
    pub min_explained_share: f64,
}

impl ResidualSettings {
    /// The daemon's shipped defaults.
    pub const SHIPPED: ResidualSettings = ResidualSettings {
        threshold: 40.0,
        ticks: 3,
        gyro_noise_rad_s: 0.02,
        identify: Some(SHIPPED_IDENTIFY),
        uncertainty: ModelUncertainty::ENVELOPE,
        min_explained_share: crate::detect::default_min_explained_share(),
    };

    /// The detector for `airframe`, starting from `saved` (an earlier
    /// flight's identification) when given; a saved model is judged with
    /// these settings' uncertainty too.
    pub fn build(
        &self,
        airframe: &Airframe,
        saved: Option<Identified>,
    ) -> Result<Residual, ResidualSetupError> {
        let mut config = ResidualConfig::default();
        config.debounce.threshold = self.threshold;
        config.debounce.ticks = self.ticks;
        config.min_explained_share = self.min_explained_share;
        let r = Residual::with_model(nominal_model(airframe, self.gyro_noise_rad_s), config)?
            .with_uncertainty(self.uncertainty)?;
        let saved = saved.map(|mut s| {
            s.model.uncertainty = self.uncertainty;
            s
        });
        match self.identify {
            Some(schedule) => r.with_identification(schedule, saved),
            None => Ok(r),
        }
    }
}

/// The residual detector could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum ResidualSetupError {
    /// The model (nominal or saved) is not usable.
    #[error(transparent)]
    Model(#[from] ResidualError),
    /// The in-flight identification could not start.
    #[error("identification: {0}")]
    Identify(#[from] crate::detect::IdentifyError),
}

/// The physics-residual detector of `crate::detect`, optionally
/// with its model identified in flight ([`InFlightIdentification`]).
#[derive(Debug)]
pub struct Residual {
    detector: ResidualDetector,
    identification: Option<InFlightIdentification>,
    fresh: Option<Identified>,
}

impl Residual {
    /// The nominal model of `airframe` with a threshold and debounce.
    pub fn new(
        airframe: &Airframe,
        gyro_noise_rad_s: f64,
        threshold: f64,
        ticks: u32,
    ) -> Result<Residual, ResidualError> {
        let model = nominal_model(airframe, gyro_noise_rad_s);
        let mut config = ResidualConfig::default();
        config.debounce.threshold = threshold;
        config.debounce.ticks = ticks;
        Residual::with_model(model, config)
    }

    /// `model` judged with the whole of `config` (debounce, window,
    /// alignment), watching stage 4→3: how the detection campaigns build the
    /// daemon's detector with the settings they calibrate.
    pub fn with_model(model: ResidualModel, config: ResidualConfig) -> Result<Residual, ResidualError> {
        Ok(Residual {
            detector: ResidualDetector::new(model, config, Stage::FourToThree)?,
            identification: None,
            fresh: None,
        })
    }

    /// Judge with `uncertainty` besides the gyro noise (see
    /// [`ModelUncertainty`]); call before [`Residual::with_identification`],
    /// whose models inherit it.
    pub fn with_uncertainty(mut self, uncertainty: ModelUncertainty) -> Result<Residual, ResidualError> {
        let mut model = self.detector.model().clone();
        model.uncertainty = uncertainty;
        self.detector.set_model(model)?;
        Ok(self)
    }

    /// Identify the model in flight on `schedule`. With `saved` (an earlier
    /// flight's identification of this vehicle) the detector uses its model
    /// from the start, and only a model from more data replaces it.
    pub fn with_identification(
        mut self,
        schedule: IdentifySchedule,
        saved: Option<Identified>,
    ) -> Result<Residual, ResidualSetupError> {
        let nominal = self.detector.model().clone();
        if let Some(s) = &saved {
            self.detector.set_model(s.model.clone())?;
        }
        let id = InFlightIdentification::new(nominal, schedule, saved.as_ref())?;
        self.identification = Some(id);
        Ok(self)
    }

    /// The model in use.
    pub fn model(&self) -> &ResidualModel {
        self.detector.model()
    }

    /// Evidence of the latest evaluated interval (the raw score a
    /// calibration replays the debounce over).
    pub fn last_evidence(&self) -> Option<&Evidence> {
        self.detector.last_evidence()
    }

    /// What the stream alignment saw.
    pub fn alignment(&self) -> &AlignmentReport {
        self.detector.alignment()
    }

    /// Forget the verdict and the streams and watch on, the model in use
    /// kept: an evaluation that counts a false alarm flies on with this. A
    /// running identification stopped at the verdict, as in the daemon,
    /// which engages there.
    pub fn reset_verdict(&mut self) {
        self.detector.reset();
    }
}

impl FaultDetector for Residual {
    fn name(&self) -> &'static str {
        "residual"
    }

    fn stage(&self) -> Stage {
        self.detector.stage()
    }

    fn update(&mut self, input: &DetectorInput, now: VehicleTime) -> Verdict {
        let verdict = self.detector.update(&input.residual, now);
        if let Some(id) = &mut self.identification {
            if verdict.fault.is_fault() || self.detector.stage() != Stage::FourToThree {
                id.stop();
            } else if let Some(identified) = id.push(&input.residual, now) {
                if self.detector.set_model(identified.model.clone()).is_ok() {
                    self.fresh = Some(identified);
                }
            }
        }
        verdict
    }

    fn enter_three_to_two(&mut self, first_failed: Motor) {
        if let Some(id) = &mut self.identification {
            id.stop();
        }
        self.detector.enter_three_to_two(first_failed);
    }

    fn take_identified(&mut self) -> Option<Identified> {
        self.fresh.take()
    }
}

/// The LSTM detectors: the 4→3 window classifier until the first loss, then
/// the 3→2 one (when given). The 3→2 model was trained on settled
/// three-motor flight under the policy, not on the first loss's recovery
/// transient — fed that transient it cried wolf in the e2e flights and
/// handed a healthy three-motor vehicle to the 2-motor policy. So its window
/// starts filling [`THREE_TO_TWO_SETTLE_S`] after the first loss and it
/// evaluates once full (200 ticks): 5 s without 3→2 LSTM detection after the
/// first loss (the residual detector has no such wait; `fused` covers it).
#[derive(Debug)]
pub struct Lstm<C> {
    four: WindowDetector<C>,
    three: Option<WindowDetector<C>>,
    stage: Stage,
    last_command: [f64; MOTOR_COUNT],
    /// Stage 3→2: the 3→2 window fills from this vehicle time on (set at the first tick of the stage).
    three_from: Option<VehicleTime>,
}

/// Settling time after the first loss before the 3→2 LSTM's window starts (s).
pub const THREE_TO_TWO_SETTLE_S: f64 = 3.0;

impl<C: WindowClassifier> Lstm<C> {
    /// The 4→3 detector and optionally the 3→2 one (built for any first
    /// failure; its stage is set at the first loss).
    pub fn new(four: WindowDetector<C>, three: Option<WindowDetector<C>>) -> Lstm<C> {
        Lstm {
            four,
            three,
            stage: Stage::FourToThree,
            last_command: [0.0; MOTOR_COUNT],
            three_from: None,
        }
    }
}

impl<C: WindowClassifier + Send + std::fmt::Debug> FaultDetector for Lstm<C> {
    fn name(&self) -> &'static str {
        "lstm"
    }

    fn stage(&self) -> Stage {
        self.stage
    }

    fn update(&mut self, input: &DetectorInput, now: VehicleTime) -> Verdict {
        if let Some(c) = input.residual.command {
            self.last_command = c.command;
        }
        let window = WindowInput {
            observation: input.observation,
            command: self.last_command,
            airborne: input.residual.airborne,
        };
        match (self.stage, self.three.as_mut()) {
            (Stage::FourToThree, _) => self.four.update(&window, now),
            (Stage::ThreeToTwo { .. }, Some(three)) => {
                let from = *self.three_from.get_or_insert(VehicleTime::from_secs_f64(
                    now.as_secs_f64() + THREE_TO_TWO_SETTLE_S,
                ));
                if now < from {
                    three.reset();
                    return Verdict::idle(self.stage, f64::INFINITY, 1);
                }
                three.update(&window, now)
            }
            (stage, None) => Verdict::idle(stage, f64::INFINITY, 1),
        }
    }

    fn window_restarts(&self) -> u64 {
        self.four.restarts() + self.three.as_ref().map_or(0, WindowDetector::restarts)
    }

    fn enter_three_to_two(&mut self, first_failed: Motor) {
        self.stage = Stage::ThreeToTwo { first_failed };
        self.three_from = None;
        if let Some(three) = self.three.as_mut() {
            three.reset();
            // The 3→2 detector was built for two classes, so this cannot fail.
            let _ = three.set_stage(self.stage);
        }
    }
}

pub use crate::detect::agreement::{Agreement, AgreementRule};

/// Consecutive ticks of agreement that confirm a motor when the config does
/// not say (`supervisor.fused_agree_ticks`' default). `eval detection --detector fused` (seed 2001 calibration grid,
/// 3.2 healthy h) admits 2 ticks at the config's default thresholds (residual
/// 12 ≈ 0.3 of its threshold, LSTM 3): one tick there let healthy
/// coincidences through out of sample; under model mismatch it chose 2 ticks.
pub const DEFAULT_AGREE_TICKS: u32 = 2;

/// Residual and LSTM detectors fused ([`crate::detect::agreement`], the same code
/// `propguard_train::detection::fused` measures): a motor is confirmed when
/// both lead it with scores at or above the agreement thresholds (lower
/// than each detector's own) for `ticks` consecutive ticks, or when the
/// residual confirms it alone with its own debounce. The LSTM alone confirms
/// nothing: over 10 h of healthy gusty flight through MAVLink
/// (tests/soak.rs) it cried wolf after 56 s, while the residual stayed
/// quiet. When they lead different motors, agreement confirms nothing and
/// the residual's own rule decides.
#[derive(Debug)]
pub struct Fused<C> {
    residual: Residual,
    lstm: Lstm<C>,
    agreement: Agreement,
    latched: Option<Verdict>,
    /// The residual's and the LSTM's verdicts at the last update.
    parts: [Option<(&'static str, Verdict)>; 2],
}

impl<C: WindowClassifier> Fused<C> {
    /// Fuse `residual` and `lstm` with the whole agreement rule.
    pub fn with_rule(residual: Residual, lstm: Lstm<C>, rule: AgreementRule) -> Fused<C> {
        Fused {
            residual,
            lstm,
            agreement: Agreement::new(rule),
            latched: None,
            parts: [None, None],
        }
    }

    /// The agreement rule flown.
    pub fn rule(&self) -> AgreementRule {
        self.agreement.rule()
    }
}

impl<C: WindowClassifier + Send + std::fmt::Debug> FaultDetector for Fused<C> {
    fn name(&self) -> &'static str {
        "fused"
    }

    fn stage(&self) -> Stage {
        self.residual.stage()
    }

    fn update(&mut self, input: &DetectorInput, now: VehicleTime) -> Verdict {
        let r = self.residual.update(input, now);
        let l = self.lstm.update(input, now);
        self.parts = [Some(("residual", r)), Some(("lstm", l))];
        if let Some(v) = self.latched {
            return v;
        }
        let residual_lead = r
            .evaluated
            .then(|| self.residual.last_evidence())
            .flatten()
            .and_then(|e| e.candidate.map(|m| (m, e.score)));
        let lstm_lead = l
            .evaluated
            .then_some(l.candidate.motor().map(|m| (m, l.score)))
            .flatten();
        let verdict = match self.agreement.push(residual_lead, lstm_lead) {
            Some(m) => Verdict {
                fault: r.stage.fault(m),
                candidate: r.stage.fault(m),
                confirmed_at: Some(now),
                ..r
            },
            _ => r,
        };
        if verdict.fault.is_fault() {
            self.latched = Some(verdict);
        }
        verdict
    }

    fn enter_three_to_two(&mut self, first_failed: Motor) {
        self.residual.enter_three_to_two(first_failed);
        self.lstm.enter_three_to_two(first_failed);
        self.agreement.reset();
        self.latched = None;
    }

    fn take_identified(&mut self) -> Option<Identified> {
        self.residual.take_identified()
    }

    fn parts(&self) -> [Option<(&'static str, Verdict)>; 2] {
        self.parts
    }

    fn window_restarts(&self) -> u64 {
        self.lstm.window_restarts()
    }
}

#[cfg(test)]
mod tests {
    use crate::detect::{CommandSample, DebounceConfig, Fault, FeatureLayout};
    use crate::observation::LAYOUT_V1_LEN;

    use super::*;

    /// Fault class 1 leads whenever motor 1's command (feature 18) is 0.
    #[derive(Debug)]
    struct CommandProbe(usize);

    impl WindowClassifier for CommandProbe {
        type Error = std::convert::Infallible;
        fn classes(&self) -> usize {
            self.0
        }
        fn logits(&mut self, window: &[f32], logits: &mut [f32]) -> Result<(), std::convert::Infallible> {
            let newest = &window[window.len() - 22..];
            logits.iter_mut().for_each(|l| *l = 0.0);
            logits[if newest[18] == 0.0 { 1 } else { 0 }] = 10.0;
            Ok(())
        }
    }

    fn detector(classes: usize, stage: Stage) -> WindowDetector<CommandProbe> {
        let debounce = DebounceConfig {
            threshold: 1.0,
            ticks: 2,
        };
        WindowDetector::new(
            CommandProbe(classes),
            FeatureLayout::V1Commands,
            3,
            0.01,
            stage,
            debounce,
        )
        .unwrap()
    }

    fn input(t_ms: u64, motor1: f64) -> DetectorInput {
        let mut o = [0.0; LAYOUT_V1_LEN];
        o[0] = 1.0;
        DetectorInput {
            residual: ResidualInput {
                gyro: None,
                command: Some(CommandSample {
                    t: VehicleTime::from_ms(t_ms),
                    command: [motor1, 0.5, 0.5, 0.5],
                }),
                attitude: None,
                airborne: true,
            },
            observation: Some(ObservationV1(o)),
        }
    }

    #[test]
    fn lstm_detector_names_the_lost_motor_then_watches_its_opposite_on_a_fresh_window() {
        let mut d = Lstm::new(
            detector(5, Stage::FourToThree),
            Some(detector(
                2,
                Stage::ThreeToTwo {
                    first_failed: Motor::M1,
                },
            )),
        );
        let mut t = 0;
        let mut step = |d: &mut Lstm<CommandProbe>, m1: f64| {
            t += 10;
            d.update(&input(t, m1), VehicleTime::from_ms(t))
        };
        for _ in 0..5 {
            assert_eq!(step(&mut d, 0.5).fault, Fault::Healthy);
        }
        step(&mut d, 0.0);
        assert_eq!(step(&mut d, 0.0).fault, Fault::MotorLost(Motor::M1));
        d.enter_three_to_two(Motor::M1);
        // 3 s of settling (300 ticks), a fresh 3-tick window, then 2 ticks of debounce.
        let settle = (THREE_TO_TWO_SETTLE_S * 100.0) as usize;
        let verdicts: Vec<Verdict> = (0..settle + 4).map(|_| step(&mut d, 0.0)).collect();
        assert!(verdicts[..settle + 2]
            .iter()
            .all(|v| !v.evaluated && !v.fault.is_fault()));
        assert!(verdicts[settle + 2].evaluated);
        assert_eq!(verdicts[settle + 3].fault, Fault::OppositeLost(Motor::M2));
    }

    #[test]
    fn lstm_window_restarts_on_a_telemetry_gap_are_counted_for_the_report() {
        let mut d = Lstm::new(detector(5, Stage::FourToThree), None);
        let evaluated = |d: &mut Lstm<CommandProbe>, ts: &[u64]| -> Vec<bool> {
            ts.iter()
                .map(|&t| d.update(&input(t, 0.5), VehicleTime::from_ms(t)).evaluated)
                .collect()
        };
        // A 3-row window: evaluated from the third row on.
        assert_eq!(evaluated(&mut d, &[10, 20, 30, 40]), [false, false, true, true]);
        assert_eq!(d.window_restarts(), 0);
        // 100 ms without a row (10 periods): the window starts over.
        assert_eq!(evaluated(&mut d, &[140, 150, 160]), [false, false, true]);
        assert_eq!(d.window_restarts(), 1);
    }
}

#[cfg(test)]
mod settings_tests {
    use super::*;

    #[test]
    fn the_shipped_detector_judges_with_the_envelope_uncertainty() {
        let r = ResidualSettings::SHIPPED.build(&Airframe::paper(), None).unwrap();
        assert_eq!(r.model().uncertainty, ModelUncertainty::ENVELOPE);
    }
}
