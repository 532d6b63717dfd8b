//! In-flight identification of the residual model from healthy flight.
//!
//! Streaming least squares: for every candidate pair (motor time constant,
//! command delay) on a bounded grid, the identifier runs its own motor-lag
//! state over the same aligned command/gyro stream and accumulates the
//! normal equations of each axis' linear model ([`super::model`]):
//! `α_a = inv_inertia·Σ B·f̄ + coupling·ω_bω_c − damping·ω_a + rotor·ρ + bias`.
//! The memory is fixed (a few 5×5 matrices per candidate), so it can run
//! through a whole flight, like recursive least squares without forgetting.
//! Closed-loop data (the autopilot's commands react to the same noisy gyro
//! that measures the response) would bias plain least squares, so roll and
//! pitch are solved with instrumental variables — the regressors of two
//! intervals earlier, correlated with the current ones through the dynamics
//! but not with the current gyro noise ([`IdentifyConfig::instrumental`]).
//! [`Identifier::solve`] picks the candidate with the smallest roll and
//! pitch residual (lag and delay chosen by fit), solves each axis as the
//! posterior mean under a Gaussian prior centred on the nominal model
//! ([`PriorStd`], weighed against the nominal residual noise), so that a
//! coefficient the flight did not excite stays nominal however long the
//! flight — a hover says little about the rigid-body coupling or the yaw
//! inertia, and a model fitted there must still hold in a spinning
//! three-motor flight — clamps every coefficient into physical bounds (inertia within
//! `inertia_scale_bounds` of nominal, |coupling| ≤ 1, …) and takes the
//! healthy residual's standard deviation from the fit.
//!
//! Feed it healthy, airborne flight only: a failure in the data is fitted as
//! model error. The result is a plain [`ResidualModel`]: serialize it to
//! save it per vehicle.

use nalgebra::{SMatrix, SVector};
use serde::{Deserialize, Serialize};

use super::align::{AlignConfig, Aligner, MotorLag};
use super::model::{ResidualModel, REGRESSORS};
use super::residual::ResidualInput;
use super::verdict::VehicleTime;
use crate::motors::MotorHealth;

/// Grid and bounds of the identification.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct IdentifyConfig {
    /// Smallest motor time constant tried (s).
    pub lag_min_s: f64,
    /// Largest motor time constant tried (s).
    pub lag_max_s: f64,
    /// Step of the time-constant grid (s).
    pub lag_step_s: f64,
    /// Most negative command delay tried (s): commands stamped late.
    pub delay_min_s: f64,
    /// Largest command delay tried (s).
    pub delay_max_s: f64,
    /// Step of the delay grid (s).
    pub delay_step_s: f64,
    /// Prior standard deviations of the coefficients around the nominal ones.
    pub prior_std: PriorStd,
    /// Identified inertia stays within these factors of nominal.
    pub inertia_scale_bounds: [f64; 2],
    /// Fewest intervals for a solution.
    pub min_samples: u64,
    /// Continuous airborne data skipped after each (re)start (s).
    pub warmup_s: f64,
    /// Instrumental variables (the regressors of two intervals earlier)
    /// instead of plain least squares: in closed loop the autopilot feeds the
    /// gyro noise back into the commands, which biases plain least squares
    /// Applied to roll and pitch; yaw stays plain least squares, because its
    /// dominant regressor (rotor spin-up, a derivative) decorrelates within two
    /// intervals and would be a weak instrument.
    pub instrumental: bool,
    /// Identify the yaw axis too (`false`: its coefficients stay nominal and
    /// its residual spread is that of the nominal coefficients on the data;
    /// the yaw data still take part in choosing the lag and delay). In closed
    /// loop the yaw fit is biased — plain least squares, since the
    /// instruments that serve roll and pitch are too weak for the rotor
    /// spin-up term — and a hover excites yaw little: in the gusty soak flight
    /// of `tests/soak.rs` it came out 18 % low, and that model named a false
    /// second failure as the three-motor vehicle spun up in yaw. The daemon
    /// leaves it off.
    #[serde(default = "identify_yaw_default")]
    pub identify_yaw: bool,
    /// Stream alignment limits.
    pub align: AlignConfig,
}

fn identify_yaw_default() -> bool {
    true
}

impl Default for IdentifyConfig {
    /// Lag 10–120 ms in 2.5 ms steps, delay −20…+20 ms in 2.5 ms steps,
    /// the default [`PriorStd`], inertia within ×0.5…×2, at least 1,000 intervals (10 s).
    fn default() -> Self {
        IdentifyConfig {
            lag_min_s: 0.010,
            lag_max_s: 0.100,
            lag_step_s: 0.0025,
            delay_min_s: -0.015,
            delay_max_s: 0.015,
            delay_step_s: 0.00125,
            prior_std: PriorStd::default(),
            inertia_scale_bounds: [0.5, 2.0],
            min_samples: 1000,
            warmup_s: 0.15,
            instrumental: true,
            identify_yaw: true,
            align: AlignConfig::default(),
        }
    }
}

/// How far each coefficient may plausibly be from the nominal model, as the
/// standard deviation of a Gaussian prior. Against the nominal residual
/// noise σ it adds `σ²/std²` to the normal equations' diagonal: the data
/// move a coefficient only as far as they carry information about it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PriorStd {
    /// Inverse inertia, relative to nominal.
    pub inv_inertia_rel: f64,
    /// Rigid-body coupling coefficient (dimensionless).
    pub coupling: f64,
    /// Damping (1/s).
    pub damping_per_s: f64,
    /// Rotor coefficient, relative to nominal (at least 1e-4 absolute).
    pub rotor_rel: f64,
    /// Constant angular-acceleration bias (rad/s²).
    pub bias_rad_s2: f64,
}

impl Default for PriorStd {
    /// Inertia ±30 %, coupling ±0.3, damping ±1 /s, rotor ±100 %, bias ±1 rad/s².
    fn default() -> Self {
        PriorStd {
            inv_inertia_rel: 0.3,
            coupling: 0.3,
            damping_per_s: 1.0,
            rotor_rel: 1.0,
            bias_rad_s2: 1.0,
        }
    }
}

impl PriorStd {
    /// The standard deviations of axis coefficients `nominal` (regressor order).
    fn of(&self, nominal: &[f64; REGRESSORS]) -> [f64; REGRESSORS] {
        [
            self.inv_inertia_rel * nominal[0].abs(),
            self.coupling,
            self.damping_per_s,
            self.rotor_rel * nominal[3].abs().max(1e-4),
            self.bias_rad_s2,
        ]
    }
}

/// Why no model came out.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum IdentifyError {
    /// Too little data.
    #[error("identification needs {needed} healthy airborne intervals, has {have}")]
    TooFewSamples {
        /// Intervals accumulated.
        have: u64,
        /// Intervals needed.
        needed: u64,
    },
    /// A bad grid.
    #[error("identification grid: {0}")]
    Grid(&'static str),
}

/// An identified model and how it was found.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Identified {
    /// The model to use.
    pub model: ResidualModel,
    /// Intervals used.
    pub samples: u64,
    /// Motor time constant chosen by fit (s).
    pub lag_s: f64,
    /// Command delay chosen by fit (s): the measured misalignment of the streams.
    pub delay_s: f64,
    /// Inertia implied per axis (kg·m²).
    pub inertia_kg_m2: [f64; 3],
    /// RMS residual of the identified model per axis (rad/s²).
    pub fit_rms_rad_s2: [f64; 3],
    /// RMS residual of the nominal model on the same data per axis (rad/s²),
    /// when the nominal lag and delay lie on the grid.
    pub nominal_rms_rad_s2: Option<[f64; 3]>,
    /// Coefficients that hit a bound (`axis.field`).
    pub clamped: Vec<String>,
    /// Whether the best lag or delay lies on the edge of the grid (widen it).
    pub at_grid_edge: bool,
}

impl Identified {
    /// Whether the fit sits on its bounds (lag or delay on the grid's edge,
    /// an inertia clamped): still usable — its residual spread is measured —
    /// but the coefficients may be the bounds rather than the vehicle, and
    /// the model's structure may not fit it (PX4 SIH: lag at the 10 ms edge,
    /// pitch inertia at ×0.5).
    pub fn at_bounds(&self) -> bool {
        self.at_grid_edge || self.clamped.iter().any(|c| c.ends_with("inv_inertia"))
    }
}

#[derive(Debug, Clone)]
struct Candidate {
    lag_s: f64,
    delay_us: i64,
    lag: MotorLag,
    xtx: [SMatrix<f64, REGRESSORS, REGRESSORS>; 3],
    xty: [SVector<f64, REGRESSORS>; 3],
    yty: [f64; 3],
    /// Instrument × regressor and instrument × measurement sums.
    zx: [SMatrix<f64, REGRESSORS, REGRESSORS>; 3],
    zy: [SVector<f64, REGRESSORS>; 3],
    /// Regressors of the last two intervals (newest first): the instruments.
    past: [Option<[SVector<f64, REGRESSORS>; 3]>; 2],
}

/// The streaming identifier.
#[derive(Debug, Clone)]
pub struct Identifier {
    nominal: ResidualModel,
    config: IdentifyConfig,
    aligner: Aligner,
    candidates: Vec<Candidate>,
    lag_count: usize,
    samples: u64,
    warm_since_us: Option<i64>,
    working: MotorHealth,
}

impl Identifier {
    /// An identifier starting from `nominal` (its coefficients are the prior
    /// and its `rotor_terms` choice is kept).
    pub fn new(nominal: ResidualModel, config: IdentifyConfig) -> Result<Identifier, IdentifyError> {
        let grid = |min: f64, max: f64, step: f64| -> Result<Vec<f64>, IdentifyError> {
            if !(min.is_finite() && max >= min && step > 0.0 && (max - min) / step <= 400.0) {
                return Err(IdentifyError::Grid("min ≤ max, step > 0, ≤ 400 points"));
            }
            let n = ((max - min) / step + 1e-9).floor() as usize + 1;
            Ok((0..n).map(|i| min + step * i as f64).collect())
        };
        let lags = grid(config.lag_min_s, config.lag_max_s, config.lag_step_s)?;
        if config.lag_min_s <= 0.0 {
            return Err(IdentifyError::Grid("lag_min_s must be > 0"));
        }
        let delays = grid(config.delay_min_s, config.delay_max_s, config.delay_step_s)?;
        let mut candidates = Vec::with_capacity(lags.len() * delays.len());
        for &d in &delays {
            for &l in &lags {
                candidates.push(Candidate {
                    lag_s: l,
                    delay_us: (d * 1e6).round() as i64,
                    lag: MotorLag::default(),
                    xtx: [SMatrix::zeros(); 3],
                    xty: [SVector::zeros(); 3],
                    yty: [0.0; 3],
                    zx: [SMatrix::zeros(); 3],
                    zy: [SVector::zeros(); 3],
                    past: [None; 2],
                });
            }
        }
        Ok(Identifier {
            aligner: Aligner::new(config.align, config.delay_min_s),
            nominal,
            config,
            candidates,
            lag_count: lags.len(),
            samples: 0,
            warm_since_us: None,
            working: MotorHealth::ALL_WORKING,
        })
    }

    /// Motors assumed to work in the data that follows (default: all four).
    /// A new health restarts the streams (the accumulated sums stay).
    pub fn set_working(&mut self, working: MotorHealth) {
        if working != self.working {
            self.working = working;
            self.restart();
        }
    }

    /// End of one flight's data: the next input starts a new stream (the sums stay).
    pub fn restart(&mut self) {
        self.aligner.reset();
        self.warm_since_us = None;
        for c in &mut self.candidates {
            c.lag = MotorLag::default();
            c.past = [None; 2];
        }
    }

    /// Add the sums of `other` (another flight of the same vehicle identified
    /// with the same nominal model and grid), so flights can be identified in
    /// parallel and pooled.
    pub fn merge(&mut self, other: &Identifier) -> Result<(), IdentifyError> {
        if other.config != self.config || other.nominal != self.nominal {
            return Err(IdentifyError::Grid("merge needs the same nominal model and grid"));
        }
        for (c, o) in self.candidates.iter_mut().zip(&other.candidates) {
            for a in 0..3 {
                c.xtx[a] += o.xtx[a];
                c.xty[a] += o.xty[a];
                c.yty[a] += o.yty[a];
                c.zx[a] += o.zx[a];
                c.zy[a] += o.zy[a];
            }
        }
        self.samples += other.samples;
        Ok(())
    }

    /// Intervals accumulated so far.
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// Take one tick of healthy flight.
    pub fn push(&mut self, input: &ResidualInput, now: VehicleTime) {
        self.aligner.push(input.gyro.as_ref(), input.command.as_ref());
        if !input.airborne {
            self.aligner.restart_gyro();
            self.warm_since_us = None;
            for c in &mut self.candidates {
                c.lag = MotorLag::default();
                c.past = [None; 2];
            }
            return;
        }
        let coverage_delay = (self.config.delay_min_s * 1e6).round() as i64;
        loop {
            let iv = match self.aligner.next(now.as_us() as i64, coverage_delay) {
                Ok(Some(iv)) => iv,
                Ok(None) => break,
                Err(_) => {
                    self.warm_since_us = None;
                    continue;
                }
            };
            let warm = *self.warm_since_us.get_or_insert(iv.t0_us);
            let use_it = (iv.t1_us - warm) as f64 * 1e-6 >= self.config.warmup_s;
            let y = iv.accel_rad_s2();
            let rate = iv.mean_rate();
            let dt = iv.dt_s();
            let m = &self.nominal;
            for c in &mut self.candidates {
                let thrust0 = c.lag.thrust_n;
                let fresh = c.lag.t_us.is_none();
                let mean = c.lag.advance(
                    &self.aligner.history,
                    iv.t1_us,
                    c.delay_us,
                    c.lag_s,
                    m.max_thrust_n,
                );
                if fresh || !use_it {
                    c.past = [None; 2];
                    continue;
                }
                let x = m.regressors(&mean, &thrust0, &c.lag.thrust_n, &rate, dt);
                let xs: [SVector<f64, REGRESSORS>; 3] =
                    std::array::from_fn(|a| SVector::from(x.axis(a, self.working)));
                for a in 0..3 {
                    c.xtx[a] += xs[a] * xs[a].transpose();
                    c.xty[a] += xs[a] * y[a];
                    c.yty[a] += y[a] * y[a];
                    if let Some(z) = &c.past[1] {
                        c.zx[a] += z[a] * xs[a].transpose();
                        c.zy[a] += z[a] * y[a];
                    }
                }
                c.past = [Some(xs), c.past[0]];
            }
            if use_it {
                self.samples += 1;
            }
        }
    }

    /// The best model so far.
    pub fn solve(&self) -> Result<Identified, IdentifyError> {
        if self.samples < self.config.min_samples {
            return Err(IdentifyError::TooFewSamples {
                have: self.samples,
                needed: self.config.min_samples,
            });
        }
        let nominal = &self.nominal;
        // Lag and delay are chosen by the roll and pitch fits (relative to their
        // best candidate): those axes are dominated by the thrust torques the
        // detector uses, while yaw mixes in rotor spin-up, which a shorter lag can
        // partly imitate when the rotor terms are off.
        let fits: Vec<([SVector<f64, REGRESSORS>; 3], [f64; 3])> = self
            .candidates
            .iter()
            .map(|c| {
                let theta: [SVector<f64, REGRESSORS>; 3] = std::array::from_fn(|a| self.ridge(c, a));
                let err = std::array::from_fn(|a| sse(c, a, &theta[a]).max(1e-300));
                (theta, err)
            })
            .collect();
        let min_err: [f64; 3] =
            std::array::from_fn(|a| fits.iter().map(|f| f.1[a]).fold(f64::INFINITY, f64::min));
        let axes_used = if nominal.rotor_terms { 3 } else { 2 };
        let cost = |f: &([SVector<f64, REGRESSORS>; 3], [f64; 3])| -> f64 {
            (0..axes_used).map(|a| f.1[a] / min_err[a]).sum()
        };
        let Some(index) = (0..fits.len()).min_by(|&i, &j| cost(&fits[i]).total_cmp(&cost(&fits[j]))) else {
            return Err(IdentifyError::Grid("empty"));
        };
        let theta = fits[index].0;
        let c = &self.candidates[index];
        let mut model = nominal.clone();
        model.motor_time_constant_s = c.lag_s;
        model.command_delay_s = c.delay_us as f64 * 1e-6;
        let mut clamped = Vec::new();
        let [lo, hi] = self.config.inertia_scale_bounds;
        let names = ["x", "y", "z"];
        let mut fitted = [SVector::<f64, REGRESSORS>::zeros(); 3];
        for a in 0..3 {
            let nom = nominal.axes[a].to_array();
            if a == 2 && !self.config.identify_yaw {
                fitted[a] = SVector::from(nom);
                continue;
            }
            let bounds = [
                (nom[0] / hi, nom[0] / lo, "inv_inertia"),
                (-1.0, 1.0, "coupling"),
                (0.0, 5.0f64.max(10.0 * nom[2]), "damping"),
                (0.0, 10.0 * nom[3].max(1e-4), "rotor"),
                (-5.0, 5.0, "bias"),
            ];
            let mut v = theta[a];
            for (j, (min, max, name)) in bounds.into_iter().enumerate() {
                let x = if v[j].is_finite() { v[j] } else { nom[j] };
                if !nominal.rotor_terms && j == 3 {
                    v[j] = nom[j];
                    continue;
                }
                let clampedv = x.clamp(min, max);
                if clampedv != x {
                    clamped.push(format!("{}.{name}", names[a]));
                }
                v[j] = clampedv;
            }
            fitted[a] = v;
            model.axes[a] = super::model::AxisModel::from_array(v.into());
        }
        let n = self.samples as f64;
        let rms: [f64; 3] = std::array::from_fn(|a| (sse(c, a, &fitted[a]).max(0.0) / n).sqrt());
        let floor = 0.2;
        model.residual_std_rad_s2 = rms.map(|r| r.max(floor));
        let nominal_index = self.candidates.iter().position(|k| {
            (k.lag_s - nominal.motor_time_constant_s).abs() < 1e-9
                && (k.delay_us as f64 * 1e-6 - nominal.command_delay_s).abs() < 1e-9
        });
        let nominal_rms = nominal_index.map(|i| {
            let k = &self.candidates[i];
            std::array::from_fn(|a| {
                let v = SVector::<f64, REGRESSORS>::from(nominal.axes[a].to_array());
                (sse(k, a, &v).max(0.0) / n).sqrt()
            })
        });
        let lag_i = index % self.lag_count;
        let delay_i = index / self.lag_count;
        let delay_count = self.candidates.len() / self.lag_count;
        let at_grid_edge =
            lag_i == 0 || lag_i + 1 == self.lag_count || delay_i == 0 || delay_i + 1 == delay_count;
        Ok(Identified {
            inertia_kg_m2: model.inertia_kg_m2(),
            lag_s: c.lag_s,
            delay_s: model.command_delay_s,
            model,
            samples: self.samples,
            fit_rms_rad_s2: rms,
            nominal_rms_rad_s2: nominal_rms,
            clamped,
            at_grid_edge,
        })
    }

    fn ridge(&self, c: &Candidate, a: usize) -> SVector<f64, REGRESSORS> {
        let nominal = self.nominal.axes[a].to_array();
        let prior = SVector::<f64, REGRESSORS>::from(nominal);
        let noise_var = self.nominal.residual_std_rad_s2[a].powi(2);
        let std = self.config.prior_std.of(&nominal);
        let (mut lhs, mut rhs) = if self.config.instrumental && a < 2 {
            (c.zx[a], c.zy[a])
        } else {
            (c.xtx[a], c.xty[a])
        };
        for j in 0..REGRESSORS {
            let d = noise_var / std[j].max(1e-12).powi(2);
            lhs[(j, j)] += d;
            rhs[j] += d * prior[j];
        }
        lhs.lu()
            .solve(&rhs)
            .filter(|t| t.iter().all(|v| v.is_finite()))
            .unwrap_or(prior)
    }
}

/// Sum of squared residuals of axis `a` with coefficients `theta`.
fn sse(c: &Candidate, a: usize, theta: &SVector<f64, REGRESSORS>) -> f64 {
    c.yty[a] - 2.0 * theta.dot(&c.xty[a]) + (theta.transpose() * c.xtx[a] * theta)[(0, 0)]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::airframe::Airframe;
    use crate::detect::testplant::Plant;

    fn identify(truth: Airframe, seconds: f64, offset_us: i64) -> Identified {
        identify_with(IdentifyConfig::default(), truth, seconds, offset_us)
    }

    /// `config` on a 5 ms lag grid, around the paper airframe, over `seconds` of the test plant flying `truth`.
    fn identify_with(config: IdentifyConfig, truth: Airframe, seconds: f64, offset_us: i64) -> Identified {
        let nominal = ResidualModel::from_airframe(&Airframe::paper(), 0.02, 0.01);
        let config = IdentifyConfig {
            lag_step_s: 0.005,
            ..config
        };
        let mut id = Identifier::new(nominal, config).unwrap();
        let mut plant = Plant::new(truth, 42);
        plant.command_stamp_offset_us = offset_us;
        for _ in 0..(seconds * 100.0) as usize {
            let (input, now) = plant.tick();
            id.push(&input, now);
        }
        id.solve().unwrap()
    }

    #[test]
    fn recovers_inertia_and_lag_errors_of_15_and_50_percent() {
        for (inertia_scale, lag_s) in [(1.15, 0.045), (0.85, 0.015), (1.15, 0.015), (0.85, 0.045)] {
            let mut truth = Airframe::paper();
            truth.inertia_kg_m2 = truth.inertia_kg_m2.map(|i| i * inertia_scale);
            truth.motor_time_constant_s = lag_s;
            let r = identify(truth.clone(), 40.0, 0);
            for a in 0..2 {
                let err = r.inertia_kg_m2[a] / truth.inertia_kg_m2[a] - 1.0;
                assert!(
                    err.abs() < 0.03,
                    "axis {a}: inertia {:?} vs {:?}",
                    r.inertia_kg_m2,
                    truth.inertia_kg_m2
                );
            }
            // Yaw is excited less and mixes in rotor spin-up: a looser bound.
            let err = r.inertia_kg_m2[2] / truth.inertia_kg_m2[2] - 1.0;
            assert!(
                err.abs() < 0.15,
                "yaw inertia {:?} vs {:?}",
                r.inertia_kg_m2,
                truth.inertia_kg_m2
            );
            assert!(
                (r.lag_s / lag_s - 1.0).abs() <= 0.15,
                "lag {} vs {lag_s}",
                r.lag_s
            );
            assert!(r.delay_s.abs() <= 0.0026, "delay {}", r.delay_s);
            assert!(
                !r.clamped.iter().any(|c| c.contains("inertia")),
                "{:?}",
                r.clamped
            );
            assert!(!r.at_grid_edge);
            let nominal = r.nominal_rms_rad_s2.unwrap();
            assert!(r.fit_rms_rad_s2[0] < nominal[0], "{r:?}");
        }
    }

    #[test]
    fn yaw_left_out_stays_nominal_while_roll_pitch_and_lag_are_identified() {
        let nominal = ResidualModel::from_airframe(&Airframe::paper(), 0.02, 0.01);
        let mut truth = Airframe::paper();
        truth.inertia_kg_m2 = truth.inertia_kg_m2.map(|i| i * 1.15);
        truth.motor_time_constant_s = 0.045;
        let without_yaw = IdentifyConfig {
            identify_yaw: false,
            ..IdentifyConfig::default()
        };
        let r = identify_with(without_yaw, truth.clone(), 40.0, 0);
        assert_eq!(r.model.axes[2], nominal.axes[2]);
        assert_eq!(r.inertia_kg_m2[2], nominal.inertia_kg_m2()[2]);
        assert!(!r.clamped.iter().any(|c| c.starts_with("z.")), "{:?}", r.clamped);
        for a in 0..2 {
            let err = r.inertia_kg_m2[a] / truth.inertia_kg_m2[a] - 1.0;
            assert!(err.abs() < 0.03, "axis {a}: {:?}", r.inertia_kg_m2);
        }
        assert!((r.lag_s / 0.045 - 1.0).abs() <= 0.15, "lag {}", r.lag_s);
        // The yaw spread is the nominal coefficients' on this flight: no
        // smaller than the identified fit's would be.
        let with_yaw = identify(truth, 40.0, 0);
        assert!(
            r.fit_rms_rad_s2[2] >= with_yaw.fit_rms_rad_s2[2],
            "{r:?} {with_yaw:?}"
        );
        assert!(!r.at_bounds(), "{r:?}");
        let edge = Identified {
            at_grid_edge: true,
            ..r.clone()
        };
        assert!(edge.at_bounds());
        let clamped = Identified {
            clamped: vec!["y.inv_inertia".into()],
            ..r
        };
        assert!(clamped.at_bounds());
    }

    #[test]
    fn pooled_flights_equal_one_long_flight_in_sample_count() {
        let nominal = ResidualModel::from_airframe(&Airframe::paper(), 0.02, 0.01);
        let config = IdentifyConfig {
            min_samples: 100,
            ..IdentifyConfig::default()
        };
        let mut pooled = Identifier::new(nominal.clone(), config).unwrap();
        let mut each = 0;
        for seed in 0..2 {
            let mut one = Identifier::new(nominal.clone(), config).unwrap();
            let mut plant = Plant::new(Airframe::paper(), seed);
            for _ in 0..300 {
                let (input, now) = plant.tick();
                one.push(&input, now);
            }
            // 299 intervals, less the first (it starts the lag state) and the 0.15 s warm-up.
            assert!((280..=285).contains(&one.samples()), "{}", one.samples());
            each += one.samples();
            pooled.merge(&one).unwrap();
        }
        assert_eq!(pooled.samples(), each);
        let r = pooled.solve().unwrap();
        assert!(
            (r.inertia_kg_m2[0] / 7e-3 - 1.0).abs() < 0.1,
            "{:?}",
            r.inertia_kg_m2
        );
        let other = Identifier::new(nominal, IdentifyConfig::default()).unwrap();
        assert!(pooled.merge(&other).is_err());
    }

    #[test]
    fn finds_a_one_tick_stream_misalignment() {
        let r = identify(Airframe::paper(), 30.0, 10_000);
        assert!((r.delay_s + 0.010).abs() <= 0.0026, "delay {}", r.delay_s);
        assert!((r.lag_s - 0.03).abs() <= 0.0051, "lag {}", r.lag_s);
    }

    #[test]
    fn refuses_too_little_data_and_bad_grids() {
        let nominal = ResidualModel::from_airframe(&Airframe::paper(), 0.02, 0.01);
        let id = Identifier::new(nominal.clone(), IdentifyConfig::default()).unwrap();
        assert!(matches!(
            id.solve(),
            Err(IdentifyError::TooFewSamples { have: 0, .. })
        ));
        let bad = IdentifyConfig {
            lag_step_s: 0.0,
            ..IdentifyConfig::default()
        };
        assert!(Identifier::new(nominal, bad).is_err());
    }
}
