//! The daemon's view of a fault detector: one object-safe trait, so the
//! supervisor can hold the residual detector today and the LSTM detectors
//! (or a fusion) later without knowing which.

use propguard_core::detect::residual::ResidualError;
use propguard_core::detect::{
    Detector, ResidualConfig, ResidualDetector, ResidualInput, ResidualModel, Stage, VehicleTime, Verdict,
    WindowClassifier, WindowDetector, WindowInput,
};
use propguard_core::motors::{Motor, MOTOR_COUNT};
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

/// The agreement thresholds of the fusion (`eval detection --detector fused`
/// chooses them on calibration flights for zero false alarms).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusedRule {
    /// Residual score at or above which it agrees.
    pub residual_agree: f64,
    /// LSTM log-odds at or above which it agrees.
    pub lstm_agree: f64,
}

/// Residual and LSTM detectors fused: a motor is confirmed when both lead it
/// with scores at or above the agreement thresholds (lower than each
/// detector's own), or when the residual confirms it alone with its own
/// debounce. The LSTM alone confirms nothing: over 10 h of healthy gusty
/// flight through MAVLink (tests/soak.rs) it cried wolf after 56 s, while
/// the residual stayed quiet. When they lead different motors, agreement
/// confirms nothing and the residual's own rule decides. The same rule as
/// `propguard_train::detection::fused`, which measures it.
#[derive(Debug)]
pub struct Fused<C> {
    residual: Residual,
    lstm: Lstm<C>,
    rule: FusedRule,
    latched: Option<Verdict>,
}

impl<C: WindowClassifier> Fused<C> {
    /// Fuse `residual` and `lstm` with `rule`.
    pub fn new(residual: Residual, lstm: Lstm<C>, rule: FusedRule) -> Fused<C> {
        Fused {
            residual,
            lstm,
            rule,
            latched: None,
        }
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
        if let Some(v) = self.latched {
            return v;
        }
        let residual_lead = r
            .evaluated
            .then(|| self.residual.0.last_evidence())
            .flatten()
            .and_then(|e| e.candidate.map(|m| (m, e.score)));
        let lstm_lead = l
            .evaluated
            .then_some(l.candidate.motor().map(|m| (m, l.score)))
            .flatten();
        let agreed = match (residual_lead, lstm_lead) {
            (Some((rm, rs)), Some((lm, ls)))
                if rm == lm && rs >= self.rule.residual_agree && ls >= self.rule.lstm_agree =>
            {
                Some(rm)
            }
            _ => None,
        };
        let verdict = if let Some(m) = agreed {
            Verdict {
                fault: r.stage.fault(m),
                candidate: r.stage.fault(m),
                confirmed_at: Some(now),
                ..r
            }
        } else {
            r
        };
        if verdict.fault.is_fault() {
            self.latched = Some(verdict);
        }
        verdict
    }

    fn enter_three_to_two(&mut self, first_failed: Motor) {
        self.residual.enter_three_to_two(first_failed);
        self.lstm.enter_three_to_two(first_failed);
        self.latched = None;
    }
}

#[cfg(test)]
mod tests {
    use propguard_core::detect::{CommandSample, DebounceConfig, Fault, FeatureLayout};
    use propguard_core::observation::LAYOUT_V1_LEN;

    use super::*;

    /// Fault class 1 leads whenever motor 1's command (feature 18) is 0.
    #[derive(Debug)]
    struct CommandProbe(usize);

    impl WindowClassifier for CommandProbe {
        type Error = String;
        fn classes(&self) -> usize {
            self.0
        }
        fn logits(&mut self, window: &[f32], logits: &mut [f32]) -> Result<(), String> {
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
}
