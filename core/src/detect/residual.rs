//! The physics-residual detector.
//!
//! Each evaluated gyro interval gives the residual `r = α_measured − α̂` (the
//! gyro difference over the interval minus [`super::model`]'s prediction
//! from the motors assumed to work), and for each hypothesis "motor k lost" its
//! signature `g_k = −c_k`, motor k's share of the prediction. Both are scaled
//! per axis by the healthy residual's standard deviation. For every onset
//! `j = 1..window_ticks` intervals ago (a generalized likelihood ratio with
//! unknown change time, so that healthy intervals before the loss do not
//! dilute it), least squares over the last `j` intervals fits the lost
//! fraction `ŝ_k = Σ r·g_k / Σ g_k·g_k`, constrained to
//! `[min_loss_fraction, max_loss_fraction]`, and its score
//! `J_k = 2 ŝ Σ r·g_k − ŝ² Σ g_k·g_k` — twice the log-likelihood ratio of
//! "motor k lost by ŝ since j intervals" against "healthy" for Gaussian
//! residuals (under "healthy" it is χ²(1)-like whatever the thrust, so one
//! threshold serves every flight condition); the best onset counts. The best-scoring motor is the candidate; its
//! posterior under equal priors is `e^{J_k/2} / (1 + Σ_j e^{J_j/2})`.
//! A candidate must also explain the evidence: its score `J_k` is what its
//! fitted loss removes from the scaled residual energy `Σ r·r` of its best
//! onset's intervals, and where `J_k / Σ r·r` is below
//! [`ResidualConfig::min_explained_share`] it is no candidate. A lost
//! motor leaves a residual along its own signature; a vehicle tumbling out
//! of the regime the model holds in leaves one the model misses on every
//! axis, which any hypothesis scores against but none explains.
//! The [`super::debounce`] rule turns candidates into a verdict.
//!
//! Stage 4→3 weighs all four motors. Stage 3→2 removes the first failed
//! motor from the prediction, weighs the three others (so that a residual
//! better explained by a neighbour does not count for the opposite) and
//! confirms only the opposite motor.
//!
//! The detector evaluates only while the vehicle is airborne (on the ground
//! the ground's reaction is not in the model) and after a warm-up of
//! `warmup_s` of continuous data, which lets the motor-lag state forget its
//! initial guess. Time alignment is [`super::align`]'s.

use serde::{Deserialize, Serialize};

use super::align::{AlignConfig, Aligner, AlignmentReport, CommandSample, GyroSample, MotorLag, Skip};
use super::debounce::{DebounceConfig, Debouncer};
use super::model::{ModelError, ResidualModel};
use super::verdict::{Fault, Stage, VehicleTime, Verdict};
use super::Detector;
use crate::motors::{Motor, MOTOR_COUNT};

/// One tick's input of the residual detector.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ResidualInput {
    /// A new gyro reading, if one arrived this tick.
    pub gyro: Option<GyroSample>,
    /// New motor commands, if they arrived this tick: the autopilot's
    /// reported outputs before PropGuard takes over, PropGuard's own after.
    pub command: Option<CommandSample>,
    /// Attitude body → NED (w, x, y, z), if known. The rotational model does
    /// not need it; it is carried so that detectors sharing this input can.
    pub attitude: Option<[f64; 4]>,
    /// Whether the vehicle is in the air (not resting on the ground).
    pub airborne: bool,
}

/// Settings of the residual detector.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ResidualConfig {
    /// Intervals in the least-squares window.
    pub window_ticks: usize,
    /// Smallest lost fraction a hypothesis may claim.
    pub min_loss_fraction: f64,
    /// Largest lost fraction a hypothesis may claim (above 1: allows for model error).
    pub max_loss_fraction: f64,
    /// Threshold on the score and consecutive evaluations to confirm.
    pub debounce: DebounceConfig,
    /// Continuous airborne data needed before evaluating (s).
    pub warmup_s: f64,
    /// Stream alignment limits.
    pub align: AlignConfig,
    /// Smallest share (0..1) of the window's scaled residual energy a
    /// candidate's fitted loss must explain (`J_k / Σ r·r`).
    #[serde(default = "default_min_explained_share")]
    pub min_explained_share: f64,
}

/// The shipped [`ResidualConfig::min_explained_share`] (also where a saved
/// config has none). Chosen on calibration seed 8101 (docs/envelope.md):
/// the false verdicts at 3→2 explained 0.41–0.79 of their window, 95 % of
/// the real losses' intervals over the threshold more than 0.82 (3→2) and
/// 0.87 (4→3).
pub const fn default_min_explained_share() -> f64 {
    0.8
}

impl Default for ResidualConfig {
    /// Window 6, loss fraction in [0.3, 1.5], a provisional threshold of 40
    /// held for 3 ticks (calibrate with `propguard-train eval detection`), 0.15 s warm-up.
    fn default() -> Self {
        ResidualConfig {
            window_ticks: 6,
            min_loss_fraction: 0.3,
            max_loss_fraction: 1.5,
            debounce: DebounceConfig {
                threshold: 40.0,
                ticks: 3,
            },
            warmup_s: 0.15,
            align: AlignConfig::default(),
            min_explained_share: default_min_explained_share(),
        }
    }
}

/// The evidence of one evaluated interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Evidence {
    /// End of the interval.
    pub t: VehicleTime,
    /// Motor whose loss scores best (restricted to the confirmable ones), if any scores > 0.
    #[serde(with = "super::verdict::motor_number::option")]
    pub candidate: Option<Motor>,
    /// Its score (0 if none).
    pub score: f64,
    /// Its fitted lost fraction.
    pub loss_fraction: f64,
    /// The share of the window's scaled residual energy its fitted loss
    /// explains (0 if none).
    pub explained_share: f64,
    /// Score of each motor's hypothesis (0 for motors not weighed).
    pub scores: [f64; MOTOR_COUNT],
    /// Scaled residual of this interval per axis (σ units).
    pub residual_sigma: [f64; 3],
}

#[derive(Debug, Clone, Copy, Default)]
struct Entry {
    r: [f64; 3],
    g: [[f64; 3]; MOTOR_COUNT],
}

/// The residual detector of one stage.
#[derive(Debug, Clone)]
pub struct ResidualDetector {
    model: ResidualModel,
    config: ResidualConfig,
    stage: Stage,
    aligner: Aligner,
    lag: MotorLag,
    window: Vec<Entry>,
    next_slot: usize,
    filled: usize,
    warm_since_us: Option<i64>,
    debouncer: Debouncer,
    last: Option<Evidence>,
    verdict: Verdict,
    /// The motors' predicted angular acceleration of the last evaluated
    /// interval (for the timing uncertainty), `None` after a gap.
    last_motor_accel: Option<[f64; 3]>,
}

/// Bad settings.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum ResidualError {
    /// The model has a bad number.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// A setting is out of range.
    #[error("residual detector setting `{0}` out of range")]
    Config(&'static str),
}

impl ResidualDetector {
    /// A detector of `stage` with `model` and `config`.
    pub fn new(
        model: ResidualModel,
        config: ResidualConfig,
        stage: Stage,
    ) -> Result<ResidualDetector, ResidualError> {
        model.validate()?;
        if config.window_ticks == 0 || config.window_ticks > 100 {
            return Err(ResidualError::Config("window_ticks (1..=100)"));
        }
        if !(config.min_loss_fraction > 0.0 && config.max_loss_fraction >= config.min_loss_fraction) {
            return Err(ResidualError::Config("min/max_loss_fraction"));
        }
        if !(config.debounce.threshold.is_finite() && config.debounce.threshold > 0.0) {
            return Err(ResidualError::Config("debounce.threshold"));
        }
        let a = &config.align;
        if !(a.max_bridged_hole_s.is_finite() && a.max_bridged_hole_s >= 0.0) {
            return Err(ResidualError::Config("align.max_bridged_hole_s"));
        }
        if !(a.bridged_std_scale.is_finite() && a.bridged_std_scale >= 1.0) {
            return Err(ResidualError::Config("align.bridged_std_scale (≥ 1)"));
        }
        if !(config.warmup_s.is_finite() && config.warmup_s >= 0.0) {
            return Err(ResidualError::Config("warmup_s"));
        }
        if !(0.0..1.0).contains(&config.min_explained_share) {
            return Err(ResidualError::Config("min_explained_share (0..1)"));
        }
        let aligner = Aligner::new(config.align, model.command_delay_s);
        let debouncer = Debouncer::new(config.debounce);
        let verdict = Verdict::idle(stage, config.debounce.threshold, debouncer.config().ticks);
        Ok(ResidualDetector {
            window: vec![Entry::default(); config.window_ticks],
            model,
            config,
            stage,
            aligner,
            lag: MotorLag::default(),
            next_slot: 0,
            filled: 0,
            warm_since_us: None,
            debouncer,
            last: None,
            verdict,
            last_motor_accel: None,
        })
    }

    /// Switch to stage 3→2 after `first_failed` was lost (keeps the streams and motor state).
    pub fn enter_three_to_two(&mut self, first_failed: Motor) {
        self.stage = Stage::ThreeToTwo { first_failed };
        self.clear_window();
        self.debouncer.reset();
        self.verdict = Verdict::idle(
            self.stage,
            self.config.debounce.threshold,
            self.debouncer.config().ticks,
        );
    }

    /// The model in use.
    pub fn model(&self) -> &ResidualModel {
        &self.model
    }

    /// Use `model` from now on (an in-flight identification's result). The
    /// streams and the motor thrust state are kept — thrust is a physical
    /// quantity, whatever lag the model assumes — so there is no warm-up;
    /// the window (scored with the old model) and the debounce run start
    /// again. A confirmed verdict stays latched.
    pub fn set_model(&mut self, model: ResidualModel) -> Result<(), ResidualError> {
        model.validate()?;
        self.aligner.set_command_delay(model.command_delay_s);
        self.model = model;
        self.clear_window();
        Ok(())
    }

    /// The settings in use.
    pub fn config(&self) -> &ResidualConfig {
        &self.config
    }

    /// What the stream alignment saw.
    pub fn alignment(&self) -> &AlignmentReport {
        self.aligner.report()
    }

    /// Evidence of the latest evaluated interval, if the last update evaluated one.
    pub fn last_evidence(&self) -> Option<&Evidence> {
        self.last.as_ref()
    }

    fn clear_window(&mut self) {
        self.filled = 0;
        self.next_slot = 0;
        self.last_motor_accel = None;
        self.debouncer.clear_run();
    }

    fn restart(&mut self) {
        self.clear_window();
        self.warm_since_us = None;
        self.aligner.restart_gyro();
    }

    /// Evaluate one interval; returns its evidence.
    fn evaluate(&mut self, iv: &super::align::Interval) -> Option<Evidence> {
        let m = &self.model;
        if self.lag.t_us.is_some_and(|t| t < iv.t0_us) {
            // After a skipped gap the motor state is still at the gap's start:
            // bring it to the interval's, or the thrust would be the mean over
            // the gap and the interval together (at 5 % loss with bursts, that
            // made healthy scores of 1200 where the threshold is 40).
            self.lag.advance(
                &self.aligner.history,
                iv.t0_us,
                m.command_delay_us(),
                m.motor_time_constant_s,
                m.max_thrust_n,
            );
        }
        let thrust0 = self.lag.thrust_n;
        let had_state = self.lag.t_us.is_some();
        let mean = self.lag.advance(
            &self.aligner.history,
            iv.t1_us,
            m.command_delay_us(),
            m.motor_time_constant_s,
            m.max_thrust_n,
        );
        if !had_state {
            return None;
        }
        // A command lost within the last two motor time constants leaves the
        // thrust unknown: not judged (the lag state runs on and recovers).
        let settle_us = (2.0 * m.motor_time_constant_s * 1e6).round() as i64;
        if !self
            .aligner
            .commands_known(iv.t0_us - settle_us, iv.t1_us, m.command_delay_us())
        {
            return None;
        }
        let warm = *self.warm_since_us.get_or_insert(iv.t0_us);
        if ((iv.t1_us - warm) as f64 * 1e-6) < self.config.warmup_s {
            return None;
        }
        let dt = iv.dt_s();
        let x = m.regressors(&mean, &thrust0, &self.lag.thrust_n, &iv.mean_rate(), dt);
        let working = self.stage.working();
        let predicted = x.predict(m, working);
        let measured = iv.accel_rad_s2();
        // Gyro noise in a finite difference scales as 1/dt, but the model's
        // own error (wind, mismatch) does not: a long interval (a lost gyro
        // sample) is weighted as a nominal one, never more (weighted 2x, one
        // lost sample made healthy scores of 1700 at 5 % loss, threshold 38).
        let scale = (m.nominal_interval_s / dt).max(1.0)
            * self
                .aligner
                .std_scale(iv.t0_us - settle_us, iv.t1_us, m.command_delay_us());
        let shares: [[f64; 3]; MOTOR_COUNT] = std::array::from_fn(|k| x.share(m, k));
        let mut motor_net = [0.0; 3];
        let mut motor_abs = [0.0; 3];
        for k in working.working() {
            for a in 0..3 {
                motor_net[a] += shares[k.index()][a];
                motor_abs[a] += shares[k.index()][a].abs();
            }
        }
        let last_motor = self.last_motor_accel.replace(motor_net);
        let u = &m.uncertainty;
        let inv_std: [f64; 3] = std::array::from_fn(|a| {
            let noise = m.residual_std_rad_s2[a] * scale;
            let rate = last_motor.map_or(0.0, |l| (motor_net[a] - l[a]).abs() / dt);
            let coupling = m.axes[a].coupling * x.body[a][0];
            1.0 / (noise * noise + u.variance(motor_abs[a], motor_net[a], coupling, rate)).sqrt()
        });
        let mut entry = Entry::default();
        for a in 0..3 {
            entry.r[a] = (measured[a] - predicted[a]) * inv_std[a];
        }
        for k in working.working() {
            for a in 0..3 {
                entry.g[k.index()][a] = -shares[k.index()][a] * inv_std[a];
            }
        }
        self.window[self.next_slot] = entry;
        self.next_slot = (self.next_slot + 1) % self.window.len();
        self.filled = (self.filled + 1).min(self.window.len());

        let (smin, smax) = (self.config.min_loss_fraction, self.config.max_loss_fraction);
        let mut scores = [0.0; MOTOR_COUNT];
        let mut fractions = [0.0; MOTOR_COUNT];
        let mut explained = [0.0; MOTOR_COUNT];
        let len = self.window.len();
        for k in working.working() {
            let (mut a_sum, mut g_sum, mut r_sum) = (0.0, 0.0, 0.0);
            // Newest first: onset j intervals ago, j = 1..filled; keep the best.
            for j in 1..=self.filled {
                let e = &self.window[(self.next_slot + len - j) % len];
                for a in 0..3 {
                    a_sum += e.r[a] * e.g[k.index()][a];
                    g_sum += e.g[k.index()][a] * e.g[k.index()][a];
                    r_sum += e.r[a] * e.r[a];
                }
                if g_sum <= 0.0 {
                    continue;
                }
                let s = (a_sum / g_sum).clamp(smin, smax);
                let score = 2.0 * s * a_sum - s * s * g_sum;
                if score > scores[k.index()] {
                    scores[k.index()] = score;
                    fractions[k.index()] = a_sum / g_sum;
                    // The score is what the fit removes from Σ r·r, so ≤ r_sum.
                    explained[k.index()] = score / r_sum;
                }
            }
        }
        let best = working
            .working()
            .max_by(|a, b| scores[a.index()].total_cmp(&scores[b.index()]))
            .filter(|k| scores[k.index()] > 0.0);
        let candidate = match (self.stage, best) {
            (Stage::ThreeToTwo { first_failed }, Some(k)) if k != first_failed.opposite() => None,
            (_, b) => b,
        }
        .filter(|k| explained[k.index()] >= self.config.min_explained_share);
        let score = candidate.map_or(0.0, |k| scores[k.index()]);
        Some(Evidence {
            t: VehicleTime::from_us(iv.t1_us as u64),
            candidate,
            score,
            loss_fraction: candidate.map_or(0.0, |k| fractions[k.index()]),
            explained_share: candidate.map_or(0.0, |k| explained[k.index()]),
            scores,
            residual_sigma: entry.r,
        })
    }

    fn posterior(scores: &[f64; MOTOR_COUNT], candidate: Option<Motor>) -> f64 {
        // log-sum-exp over "healthy" (log-likelihood 0) and each motor (J/2).
        let top = scores.iter().fold(0.0f64, |a, &s| a.max(0.5 * s));
        let total = (-top).exp() + scores.iter().map(|&s| (0.5 * s - top).exp()).sum::<f64>();
        let mine = candidate.map_or(0.0, |k| 0.5 * scores[k.index()]);
        (mine - top).exp() / total
    }
}

impl Detector for ResidualDetector {
    type Input = ResidualInput;

    fn stage(&self) -> Stage {
        self.stage
    }

    fn update(&mut self, input: &ResidualInput, now: VehicleTime) -> Verdict {
        self.last = None;
        self.aligner.push(input.gyro.as_ref(), input.command.as_ref());
        let mut evaluated = false;
        if !input.airborne {
            self.restart();
        } else {
            let now_us = now.as_us() as i64;
            let delay = self.model.command_delay_us();
            loop {
                match self.aligner.next(now_us, delay) {
                    Ok(Some(iv)) => {
                        if let Some(ev) = self.evaluate(&iv) {
                            evaluated = true;
                            self.debouncer.push(ev.candidate, ev.score, now);
                            self.last = Some(ev);
                        }
                    }
                    Ok(None) => break,
                    Err(Skip::Gap | Skip::Stale) => self.clear_window(),
                }
            }
        }
        let v = &mut self.verdict;
        v.evaluated = evaluated;
        if let Some(ev) = &self.last {
            v.candidate = ev.candidate.map_or(Fault::Healthy, |k| self.stage.fault(k));
            v.score = ev.score;
            v.probability = Self::posterior(&ev.scores, ev.candidate);
        } else if !input.airborne {
            v.candidate = Fault::Healthy;
            v.score = 0.0;
            v.probability = 1.0;
        }
        v.first_exceeded = self.debouncer.exceeded_since();
        v.held_ticks = self.debouncer.held_ticks();
        if let Some((k, t)) = self.debouncer.confirmed() {
            v.fault = self.stage.fault(k);
            v.confirmed_at = Some(t);
        }
        *v
    }

    fn reset(&mut self) {
        self.restart();
        self.debouncer.reset();
        self.aligner.reset();
        self.lag = MotorLag::default();
        self.last = None;
        self.verdict = Verdict::idle(
            self.stage,
            self.config.debounce.threshold,
            self.debouncer.config().ticks,
        );
    }
}

#[cfg(test)]
mod tests;
