//! The learned (LSTM) detectors' side of the [`Detector`] contract: a
//! fixed-capacity ring window of feature rows, a window classifier run every
//! tick once the window is full, and the shared [`Debouncer`].
//!
//! The classifier itself is injected ([`WindowClassifier`]): the daemon runs
//! the ONNX model through ONNX Runtime, the trainer its own network — the
//! same weights, checked equal to 1e-5 in the tests of both.
//!
//! Classes: 0 = healthy; stage 4→3: class `k` (1..=4) = motor `k` lost;
//! stage 3→2: class 1 = the motor opposite the first failure lost. The
//! evidence of a tick is the leading fault class and its log-odds against
//! healthy, `score = logit_k − logit_0` (so a threshold of 0 means "more
//! likely lost than healthy"); the verdict's probability is the softmax
//! probability of that class.
//!
//! Windows: a row is pushed every tick the input is fresh; a stale tick (no
//! input) empties the window, so a classifier never sees a window with a
//! hole. So does a row more than [`MAX_ROW_GAP_PERIODS`] tick periods after
//! the one before it (attitude samples lost on the link, or a daemon that
//! fell behind its telemetry, never tick at all): the classifier was trained
//! on rows one period apart, and two stretches of flight joined as if
//! adjacent look like a fault to it (over MAVLink at 30× real time, with
//! 0.2–0.3 s of samples dropped by a daemon that could not keep up, the
//! 4→3 LSTM named a healthy motor lost within 13 s, every time). A gap of
//! up to 2 periods (one sample lost) is bridged. The classifier runs only
//! when the window is full and the vehicle is airborne — from the first full
//! window on, with no blind spot in flight.

use super::debounce::{DebounceConfig, Debouncer};
use super::verdict::{Stage, VehicleTime, Verdict};
use super::Detector;
use crate::motors::{Motor, MOTOR_COUNT};
use crate::observation::{ObservationV1, LAYOUT_V1_LEN};

/// The features of one tick a learned detector reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FeatureLayout {
    /// Observation layout v1 (the paper's 18 numbers).
    V1,
    /// Layout v1 then the four normalized motor commands the autopilot (or
    /// PropGuard after takeover) sends, in PX4 motor order (22 numbers).
    V1Commands,
}

impl FeatureLayout {
    /// Every layout.
    pub const ALL: [FeatureLayout; 2] = [FeatureLayout::V1, FeatureLayout::V1Commands];

    /// Identifier in model metadata.
    pub fn id(self) -> &'static str {
        match self {
            FeatureLayout::V1 => "v1",
            FeatureLayout::V1Commands => "v1+motor_commands",
        }
    }

    /// The layout of an identifier.
    pub fn from_id(id: &str) -> Option<FeatureLayout> {
        FeatureLayout::ALL.into_iter().find(|l| l.id() == id)
    }

    /// Numbers per tick.
    pub fn width(self) -> usize {
        match self {
            FeatureLayout::V1 => LAYOUT_V1_LEN,
            FeatureLayout::V1Commands => LAYOUT_V1_LEN + MOTOR_COUNT,
        }
    }

    /// Write this tick's features into `out` (`width()` numbers).
    pub fn write(self, observation: &ObservationV1, command: &[f64; MOTOR_COUNT], out: &mut [f32]) {
        for (o, v) in out.iter_mut().zip(observation.0.iter()) {
            *o = *v as f32;
        }
        if self == FeatureLayout::V1Commands {
            for (o, v) in out[LAYOUT_V1_LEN..].iter_mut().zip(command) {
                *o = *v as f32;
            }
        }
    }
}

/// What a learned detector reads in one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindowInput {
    /// The assembled observation, `None` when the state is stale.
    pub observation: Option<ObservationV1>,
    /// Motor commands in effect (normalized 0..1, PX4 order).
    pub command: [f64; MOTOR_COUNT],
    /// Whether the vehicle is in the air.
    pub airborne: bool,
}

/// A classifier of whole windows: `window` is `steps × width` numbers, oldest
/// row first; writes one logit per class into `logits`.
pub trait WindowClassifier {
    /// Error of one evaluation.
    type Error: std::fmt::Display;
    /// Classes (healthy first).
    fn classes(&self) -> usize;
    /// Evaluate one window.
    fn logits(&mut self, window: &[f32], logits: &mut [f32]) -> Result<(), Self::Error>;
}

/// The raw evidence of one evaluation (before the debounce).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindowEvidence {
    /// The leading fault class's motor.
    pub candidate: Motor,
    /// Its log-odds against healthy.
    pub score: f64,
    /// Its softmax probability.
    pub probability: f64,
}

/// The leading fault class of `logits` for `stage`: (motor, log-odds vs
/// healthy, probability). `None` for a stage the classes do not fit.
pub fn evidence(stage: Stage, logits: &[f32]) -> Option<WindowEvidence> {
    let (class, motor) = match stage {
        Stage::FourToThree if logits.len() == MOTOR_COUNT + 1 => {
            let k = (1..=MOTOR_COUNT).max_by(|&a, &b| logits[a].total_cmp(&logits[b]))?;
            (k, Motor::from_index(k - 1)?)
        }
        Stage::ThreeToTwo { first_failed } if logits.len() == 2 => (1, first_failed.opposite()),
        _ => return None,
    };
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let sum: f64 = logits.iter().map(|&l| f64::from(l - max).exp()).sum();
    Some(WindowEvidence {
        candidate: motor,
        score: f64::from(logits[class]) - f64::from(logits[0]),
        probability: f64::from(logits[class] - max).exp() / sum,
    })
}

/// Errors of a window detector.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum WindowDetectorError {
    /// The classifier has the wrong number of classes for the stage.
    #[error("classifier has {got} classes; stage {stage:?} needs {want}")]
    Classes {
        /// Stage.
        stage: Stage,
        /// Classes needed.
        want: usize,
        /// Classes the classifier has.
        got: usize,
    },
    /// A window of zero steps.
    #[error("window of 0 steps")]
    EmptyWindow,
    /// A tick period that is not a positive number of seconds.
    #[error("tick period {0} s: expected a positive number of seconds")]
    Period(f64),
}

/// The longest interval between two rows, in tick periods, that a window
/// bridges; a longer one starts the window over.
pub const MAX_ROW_GAP_PERIODS: f64 = 2.5;

/// Classes a stage's classifier needs.
pub fn classes_for(stage: Stage) -> usize {
    match stage {
        Stage::FourToThree => MOTOR_COUNT + 1,
        Stage::ThreeToTwo { .. } => 2,
    }
}

/// A learned detector: ring window → classifier → evidence → debounce.
#[derive(Debug)]
pub struct WindowDetector<C> {
    classifier: C,
    layout: FeatureLayout,
    steps: usize,
    stage: Stage,
    debouncer: Debouncer,
    /// Ring of `steps` rows; `head` is the next row to write.
    ring: Vec<f32>,
    head: usize,
    filled: usize,
    window: Vec<f32>,
    logits: Vec<f32>,
    last: Option<WindowEvidence>,
    errors: u64,
    /// Tick period of the rows (s).
    period_s: f64,
    /// When the newest row was pushed.
    last_row: Option<VehicleTime>,
    restarts: u64,
}

impl<C: WindowClassifier> WindowDetector<C> {
    /// A detector of `stage` over windows of `steps` rows, one every
    /// `period_s` (the model's `dt_s`).
    pub fn new(
        classifier: C,
        layout: FeatureLayout,
        steps: usize,
        period_s: f64,
        stage: Stage,
        debounce: DebounceConfig,
    ) -> Result<WindowDetector<C>, WindowDetectorError> {
        if steps == 0 {
            return Err(WindowDetectorError::EmptyWindow);
        }
        if !(period_s.is_finite() && period_s > 0.0) {
            return Err(WindowDetectorError::Period(period_s));
        }
        let want = classes_for(stage);
        if classifier.classes() != want {
            return Err(WindowDetectorError::Classes {
                stage,
                want,
                got: classifier.classes(),
            });
        }
        let width = layout.width();
        Ok(WindowDetector {
            logits: vec![0.0; classifier.classes()],
            classifier,
            layout,
            steps,
            stage,
            debouncer: Debouncer::new(debounce),
            ring: vec![0.0; steps * width],
            head: 0,
            filled: 0,
            window: vec![0.0; steps * width],
            last: None,
            errors: 0,
            period_s,
            last_row: None,
            restarts: 0,
        })
    }

    /// Watch for the opposite of `first_failed` from now on (stage 3→2
    /// classifiers only; the window is kept: it holds the flight since).
    pub fn set_stage(&mut self, stage: Stage) -> Result<(), WindowDetectorError> {
        let want = classes_for(stage);
        if self.classifier.classes() != want {
            return Err(WindowDetectorError::Classes {
                stage,
                want,
                got: self.classifier.classes(),
            });
        }
        self.stage = stage;
        self.debouncer.reset();
        self.last = None;
        Ok(())
    }

    /// The evidence of the latest evaluation.
    pub fn last_evidence(&self) -> Option<WindowEvidence> {
        self.last
    }

    /// Classifier evaluations that failed (each treated as "not evaluated").
    pub fn errors(&self) -> u64 {
        self.errors
    }

    /// Windows started over because a row came more than
    /// [`MAX_ROW_GAP_PERIODS`] periods after the one before it.
    pub fn restarts(&self) -> u64 {
        self.restarts
    }

    /// Window length (ticks).
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Whether the window is full.
    pub fn is_full(&self) -> bool {
        self.filled == self.steps
    }

    fn verdict(&self, evaluated: bool) -> Verdict {
        let config = self.debouncer.config();
        let mut v = Verdict::idle(self.stage, config.threshold, config.ticks);
        v.evaluated = evaluated;
        v.held_ticks = self.debouncer.held_ticks();
        v.first_exceeded = self.debouncer.exceeded_since();
        if let Some(e) = self.last {
            v.candidate = self.stage.fault(e.candidate);
            v.probability = e.probability;
            v.score = e.score;
        }
        if let Some((m, at)) = self.debouncer.confirmed() {
            v.fault = self.stage.fault(m);
            v.confirmed_at = Some(at);
        }
        v
    }
}

impl<C: WindowClassifier> Detector for WindowDetector<C> {
    type Input = WindowInput;

    fn stage(&self) -> Stage {
        self.stage
    }

    fn update(&mut self, input: &WindowInput, now: VehicleTime) -> Verdict {
        let Some(obs) = input.observation.filter(ObservationV1::is_finite) else {
            self.filled = 0;
            self.last_row = None;
            self.last = None;
            self.debouncer.clear_run();
            return self.verdict(false);
        };
        if let Some(before) = self.last_row {
            let gap_s = now.secs_since(before);
            if !(gap_s > 0.0 && gap_s <= MAX_ROW_GAP_PERIODS * self.period_s) && self.filled > 0 {
                self.filled = 0;
                self.restarts += 1;
            }
        }
        self.last_row = Some(now);
        let width = self.layout.width();
        let row = self.head * width;
        self.layout
            .write(&obs, &input.command, &mut self.ring[row..row + width]);
        self.head = (self.head + 1) % self.steps;
        self.filled = (self.filled + 1).min(self.steps);
        if !self.is_full() || !input.airborne {
            self.last = None;
            self.debouncer.clear_run();
            return self.verdict(false);
        }
        // Oldest row first: the ring from `head` on, then up to `head`.
        let split = self.head * width;
        let n = self.ring.len();
        self.window[..n - split].copy_from_slice(&self.ring[split..]);
        self.window[n - split..].copy_from_slice(&self.ring[..split]);
        if let Err(_e) = self.classifier.logits(&self.window, &mut self.logits) {
            self.errors += 1;
            self.last = None;
            self.debouncer.clear_run();
            return self.verdict(false);
        }
        self.last = evidence(self.stage, &self.logits);
        match self.last {
            Some(e) => self.debouncer.push(Some(e.candidate), e.score, now),
            None => self.debouncer.push(None, 0.0, now),
        };
        self.verdict(true)
    }

    fn reset(&mut self) {
        self.filled = 0;
        self.head = 0;
        self.last_row = None;
        self.last = None;
        self.debouncer.reset();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::detect::Fault;
    use crate::motors::MotorHealth;

    /// Logits from the last row: healthy unless feature 0 (R₀₀) of the newest
    /// row is below 0.5, then motor 3; records the windows it saw.
    #[derive(Debug, Default)]
    struct Probe {
        seen: Vec<Vec<f32>>,
    }

    impl WindowClassifier for Probe {
        type Error = std::convert::Infallible;
        fn classes(&self) -> usize {
            5
        }
        fn logits(&mut self, window: &[f32], logits: &mut [f32]) -> Result<(), std::convert::Infallible> {
            self.seen.push(window.to_vec());
            let newest = &window[window.len() - FeatureLayout::V1.width()..];
            logits.copy_from_slice(&[0.0; 5]);
            if newest[0] < 0.5 {
                logits[3] = 5.0;
            } else {
                logits[0] = 5.0;
            }
            Ok(())
        }
    }

    fn obs(v: f64) -> ObservationV1 {
        let mut o = [0.0; LAYOUT_V1_LEN];
        o[0] = v;
        ObservationV1(o)
    }

    fn input(v: f64) -> WindowInput {
        WindowInput {
            observation: Some(obs(v)),
            command: [0.5; 4],
            airborne: true,
        }
    }

    fn detector(steps: usize, ticks: u32) -> WindowDetector<Probe> {
        WindowDetector::new(
            Probe::default(),
            FeatureLayout::V1,
            steps,
            0.01,
            Stage::FourToThree,
            DebounceConfig {
                threshold: 1.0,
                ticks,
            },
        )
        .unwrap()
    }

    #[test]
    fn evaluates_from_the_first_full_window_in_time_order() {
        let mut d = detector(3, 1);
        for k in 0..5 {
            let v = d.update(&input(1.0 + k as f64), VehicleTime::from_ms(10 * k));
            assert_eq!(v.evaluated, k >= 2, "tick {k}");
        }
        let seen = &d.classifier.seen;
        assert_eq!(seen.len(), 3);
        let firsts: Vec<f32> = seen[2].chunks(18).map(|r| r[0]).collect();
        assert_eq!(firsts, vec![3.0, 4.0, 5.0], "oldest row first");
    }

    #[test]
    fn confirms_after_the_debounce_and_names_the_motor() {
        let mut d = detector(2, 3);
        let mut verdicts = Vec::new();
        for k in 0..8 {
            let v = if k < 4 { 1.0 } else { 0.0 };
            verdicts.push(d.update(&input(v), VehicleTime::from_ms(10 * k)));
        }
        assert!(verdicts[..6].iter().all(|v| !v.fault.is_fault()));
        assert_eq!(verdicts[6].fault, Fault::MotorLost(Motor::M3));
        assert_eq!(verdicts[6].confirmed_at, Some(VehicleTime::from_ms(60)));
        assert!((verdicts[6].probability - 5f64.exp() / (5f64.exp() + 4.0)).abs() < 1e-6);
    }

    #[test]
    fn a_stale_tick_empties_the_window_and_the_ground_is_not_evaluated() {
        let mut d = detector(2, 1);
        d.update(&input(1.0), VehicleTime::from_ms(0));
        d.update(&input(1.0), VehicleTime::from_ms(10));
        let stale = WindowInput {
            observation: None,
            ..input(1.0)
        };
        assert!(!d.update(&stale, VehicleTime::from_ms(20)).evaluated);
        assert!(!d.update(&input(0.0), VehicleTime::from_ms(30)).evaluated);
        let ground = WindowInput {
            airborne: false,
            ..input(0.0)
        };
        assert!(!d.update(&ground, VehicleTime::from_ms(40)).evaluated);
        assert!(!d.update(&ground, VehicleTime::from_ms(50)).fault.is_fault());
        assert!(d.update(&input(0.0), VehicleTime::from_ms(60)).fault.is_fault());
    }

    #[test]
    fn a_gap_in_the_rows_starts_the_window_over_and_one_lost_sample_is_bridged() {
        let mut d = detector(3, 1);
        for k in 0..3 {
            assert_eq!(
                d.update(&input(1.0), VehicleTime::from_ms(10 * k)).evaluated,
                k == 2
            );
        }
        // One sample lost (20 ms): bridged, still evaluated.
        assert!(d.update(&input(1.0), VehicleTime::from_ms(40)).evaluated);
        assert_eq!(d.restarts(), 0);
        // 30 ms: started over, evaluated again only when three rows are in.
        assert!(!d.update(&input(2.0), VehicleTime::from_ms(70)).evaluated);
        assert_eq!(d.restarts(), 1);
        assert!(!d.update(&input(3.0), VehicleTime::from_ms(80)).evaluated);
        assert!(d.update(&input(4.0), VehicleTime::from_ms(90)).evaluated);
        let newest: Vec<f32> = d
            .classifier
            .seen
            .last()
            .unwrap()
            .chunks(18)
            .map(|r| r[0])
            .collect();
        assert_eq!(newest, vec![2.0, 3.0, 4.0], "no row from before the gap");
        // Time going backwards starts over too.
        assert!(!d.update(&input(1.0), VehicleTime::from_ms(50)).evaluated);
        assert_eq!(d.restarts(), 2);
    }

    #[test]
    fn a_period_that_is_not_positive_is_an_error() {
        for period_s in [0.0, -0.01, f64::NAN] {
            let err = WindowDetector::new(
                Probe::default(),
                FeatureLayout::V1,
                3,
                period_s,
                Stage::FourToThree,
                DebounceConfig {
                    threshold: 1.0,
                    ticks: 1,
                },
            )
            .unwrap_err();
            assert!(matches!(err, WindowDetectorError::Period(_)), "{err}");
        }
    }

    #[test]
    fn a_wrong_classifier_for_the_stage_is_an_error() {
        let stage = Stage::ThreeToTwo {
            first_failed: Motor::M1,
        };
        let err = WindowDetector::new(
            Probe::default(),
            FeatureLayout::V1,
            4,
            0.01,
            stage,
            DebounceConfig {
                threshold: 0.0,
                ticks: 1,
            },
        )
        .unwrap_err();
        assert_eq!(
            err,
            WindowDetectorError::Classes {
                stage,
                want: 2,
                got: 5
            }
        );
        assert_eq!(stage.working(), MotorHealth::ALL_WORKING.with_failed(Motor::M1));
    }

    #[test]
    fn three_to_two_evidence_names_the_opposite_motor() {
        let stage = Stage::ThreeToTwo {
            first_failed: Motor::M1,
        };
        let e = evidence(stage, &[0.0, 2.0]).unwrap();
        assert_eq!(e.candidate, Motor::M1.opposite());
        assert!((e.score - 2.0).abs() < 1e-12);
        assert!((e.probability - 1.0 / (1.0 + (-2.0f64).exp())).abs() < 1e-9);
        assert_eq!(evidence(stage, &[0.0; 5]), None);
    }

    #[test]
    fn feature_layouts_write_observation_then_commands() {
        let mut out = [0.0f32; 22];
        FeatureLayout::V1Commands.write(&obs(0.25), &[0.1, 0.2, 0.3, 0.4], &mut out);
        assert_eq!(out[0], 0.25);
        assert_eq!(&out[18..], &[0.1, 0.2, 0.3, 0.4]);
        assert_eq!(
            FeatureLayout::from_id("v1+motor_commands"),
            Some(FeatureLayout::V1Commands)
        );
        assert_eq!(FeatureLayout::from_id("v2"), None);
    }
}
