//! The `eval failure-rate` and `eval tracking` commands: what a policy
//! evaluation flies (the failure case, the policy, the decision core's
//! parameters) and how its result is printed and drawn.

use std::path::PathBuf;

use anyhow::Context;
use propguard_core::motors::{Motor, MotorHealth};
use propguard_core::shown_target::TargetShaping;
use propguard_core::Airframe;
use propguard_train::plot::{Panel, Series};
use propguard_train::vehicle::VehicleSpec;

use crate::{plot_grid_or_warn, plot_or_warn};

#[derive(Debug, clap::Args)]
pub(crate) struct TrackingArgs {
    #[command(flatten)]
    case: EvalCase,
    /// Seed of the take-off headings of `--runs`. A single flight has no
    /// random part (the policy flies the true state in still air), so it is
    /// the same for every seed; `--heading-deg` and `--step-ne-m` vary it.
    #[arg(long, default_value_t = 1001)]
    seed: u64,
    /// Fly this many flights from take-off headings spread over the circle
    /// (stratified, drawn from `--seed`) and report the spread of the
    /// errors; 1 = the paper's single flight, facing north.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=10_000))]
    runs: u32,
    /// Heading on the ground before the take-off, one flight (degrees; the
    /// paper's flight: 0). Reproduces one flight of `--runs`.
    #[arg(
        long,
        default_value_t = 0.0,
        allow_hyphen_values = true,
        conflicts_with = "runs"
    )]
    heading_deg: f64,
    /// The step at t = 10 s, north,east in metres (the paper's: 0,1). Other
    /// directions show a hold error that the paper's direction hides.
    #[arg(long, value_delimiter = ',', default_values_t = [0.0, 1.0], allow_hyphen_values = true)]
    step_ne_m: Vec<f64>,
    /// Also write the JSON here (and the trajectory CSV beside it).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// The checked `--step-ne-m` as a NED vector.
pub(crate) fn step_ned_m(north_east_m: &[f64]) -> anyhow::Result<nalgebra::Vector3<f64>> {
    match north_east_m {
        [n, e] if n.is_finite() && e.is_finite() && n.hypot(*e) <= 3.0 => {
            Ok(nalgebra::Vector3::new(*n, *e, 0.0))
        }
        other => anyhow::bail!("--step-ne-m takes north,east within 3 m of the target, not {other:?}"),
    }
}

/// `--heading-deg` in radians.
pub(crate) fn heading_rad(degrees: f64) -> anyhow::Result<f64> {
    if degrees.is_finite() && degrees.abs() <= 360.0 {
        Ok(degrees.to_radians())
    } else {
        anyhow::bail!("--heading-deg takes degrees within ±360, not {degrees}")
    }
}

/// What an evaluation flies: the failure case, the policy and the airframe.
#[derive(Debug, clap::Args)]
pub(crate) struct EvalCase {
    /// Working motors: 4, 3 or 2.
    #[arg(long)]
    motors: u8,
    /// Failed motors (default: 1 for three motors, 1,2 for two).
    #[arg(long, value_delimiter = ',')]
    failed: Vec<u8>,
    /// Policy ONNX (default: onnx/policy_<motors>.onnx).
    #[arg(long)]
    policy: Option<PathBuf>,
    /// Airframe the decision core believes: preset or TOML file (the daemon's `airframe`).
    #[arg(long, default_value = "paper")]
    airframe: String,
    /// Vehicle the simulator flies: `nominal` (the `--airframe`), `envelope`
    /// (one drawn per run from the airframe's envelope) or a preset / TOML file.
    #[arg(long, default_value = "nominal")]
    vehicle: String,
    /// Integral gain of the vertical target trim (1/s; 0 = none; default:
    /// what the policy file records, as the daemon flies it).
    #[arg(long)]
    trim_gain: Option<f64>,
    /// Integral gain of the horizontal target trim, three or four motors
    /// (1/s; 0 = none; default: what the policy
    /// file records).
    #[arg(long)]
    horizontal_trim_gain: Option<f64>,
    /// Integral gain of the horizontal target trim with two motors (1/s; 0
    /// = none; default: what the policy file records).
    #[arg(long)]
    two_motor_horizontal_trim_gain: Option<f64>,
    /// Speed limit of the target the policy is shown once a motor is lost (m/s; 0 = none;
    /// default: what the policy file records).
    #[arg(long)]
    target_speed: Option<f64>,
    /// Gain on a small horizontal error shown to the two-motor policy (1 = none;
    /// default: what the policy file records).
    #[arg(long)]
    two_motor_error_gain: Option<f64>,
    /// Velocity lead of the two-motor policy's target (s; 0 = none; default:
    /// what the policy file records).
    #[arg(long)]
    two_motor_velocity_lead: Option<f64>,
    /// Latency compensation (ms; 0 = none; default: the daemon's
    /// `supervisor.predict_ms`): the policy is shown the state this far ahead.
    #[arg(long, default_value_t = propguard_core::supervisor::SupervisorParams::default().predict_ms)]
    predict_ms: u64,
    /// What flies three and two motors: `ppo` (the policy) or `model-based`
    /// (the classic controller of the decision core; the policy file then
    /// only gives the control period). The daemon's `supervisor.controller`.
    #[arg(long, default_value = "ppo", value_parser = parse_controller)]
    controller: propguard_core::supervisor::Controller,
}

pub(crate) fn parse_controller(s: &str) -> Result<propguard_core::supervisor::Controller, String> {
    s.parse()
        .map_err(|e: propguard_core::supervisor::UnknownName| e.to_string())
}

impl EvalCase {
    /// What the decision core is told: the daemon's defaults, the shaping
    /// `policy` records, and what the flags say instead.
    fn params(
        &self,
        policy: &propguard_train::fly::TrainedPolicy,
    ) -> anyhow::Result<propguard_core::supervisor::SupervisorParams> {
        use propguard_core::policy::PolicyModel;
        anyhow::ensure!(
            self.predict_ms <= 100,
            "--predict-ms takes 0..=100 ms, not {}",
            self.predict_ms
        );
        Ok(propguard_core::supervisor::SupervisorParams {
            shaping: self.shaping(policy.info().shaping.as_ref())?,
            predict_ms: self.predict_ms,
            controller: self.controller,
            ..Default::default()
        })
    }

    /// How the policy's target is shaped: what the policy file records
    /// (`measured`; the built-in default where it records nothing), with
    /// each shaping flag given instead.
    fn shaping(&self, measured: Option<&TargetShaping>) -> anyhow::Result<TargetShaping> {
        let flags = [
            ("--trim-gain", self.trim_gain, 0.0),
            ("--horizontal-trim-gain", self.horizontal_trim_gain, 0.0),
            (
                "--two-motor-horizontal-trim-gain",
                self.two_motor_horizontal_trim_gain,
                0.0,
            ),
            ("--target-speed", self.target_speed, 0.0),
            ("--two-motor-error-gain", self.two_motor_error_gain, 1.0),
            ("--two-motor-velocity-lead", self.two_motor_velocity_lead, 0.0),
        ];
        let mut v = measured.copied().unwrap_or(TargetShaping::DEFAULT).values();
        for (i, (flag, set, min)) in flags.into_iter().enumerate() {
            if let Some(x) = set {
                anyhow::ensure!(
                    x.is_finite() && x >= min,
                    "{flag} must be a finite number ≥ {min}, not {x}"
                );
                v[i] = x;
            }
        }
        Ok(TargetShaping::from_values(v))
    }

    /// The airframe, the real motor health and the policy (checked against
    /// the case: its control map must exist for `health`).
    fn resolve(&self) -> anyhow::Result<(Airframe, MotorHealth, propguard_train::fly::TrainedPolicy)> {
        let airframe = Airframe::resolve(&self.airframe).map_err(|e| anyhow::anyhow!("--airframe: {e}"))?;
        let health = health_from(self.motors, &self.failed)?;
        let path = self
            .policy
            .clone()
            .unwrap_or_else(|| PathBuf::from(format!("onnx/policy_{}.onnx", self.motors)));
        let file = load_policy(Some(&path), self.motors, health)?;
        file.action_map(&airframe, health)?;
        let policy = propguard_train::fly::TrainedPolicy::new(std::sync::Arc::new(file), &path)?;
        Ok((airframe, health, policy))
    }

    /// The `--vehicle`.
    fn vehicle(&self) -> anyhow::Result<VehicleSpec> {
        VehicleSpec::parse(&self.vehicle)
    }
}

#[derive(Debug, clap::Args)]
pub(crate) struct FailureRateArgs {
    #[command(flatten)]
    case: EvalCase,
    /// Runs.
    #[arg(long, default_value_t = 500)]
    runs: usize,
    /// Seed of the initial states (never a training seed).
    #[arg(long, default_value_t = 1001)]
    seed: u64,
    /// Flight time per run (s).
    #[arg(long, default_value_t = 10.0)]
    flight_s: f64,
    /// Also write the JSON here.
    #[arg(long)]
    out: Option<PathBuf>,
}

/// Which motors fail, as the CLI says it: `--motors 3 --failed 1`.
pub(crate) fn health_from(motors: u8, failed: &[u8]) -> anyhow::Result<MotorHealth> {
    let mut health = MotorHealth::ALL_WORKING;
    let defaults: &[u8] = match motors {
        4 => &[],
        3 => &[1],
        2 => &[1, 2],
        other => anyhow::bail!("--motors must be 4, 3 or 2, not {other}"),
    };
    let failed = if failed.is_empty() { defaults } else { failed };
    for &m in failed {
        let motor = Motor::from_number(m).with_context(|| format!("--failed {m}: motors are 1..4"))?;
        health = health.with_failed(motor);
    }
    anyhow::ensure!(
        health.working_count() == usize::from(motors),
        "--failed {failed:?} leaves {} motors, not --motors {motors}",
        health.working_count()
    );
    if motors == 2 {
        let f: Vec<Motor> = health.failed().collect();
        anyhow::ensure!(
            f[0].opposite() == f[1],
            "two failed motors must be an opposing pair (1,2) or (3,4)"
        );
    }
    Ok(health)
}

pub(crate) fn eval_failure_rate(args: &FailureRateArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.runs > 0, "--runs must be > 0");
    anyhow::ensure!(
        args.flight_s.is_finite() && args.flight_s > 0.0,
        "--flight-s must be > 0"
    );
    let (airframe, health, policy) = args.case.resolve()?;
    let vehicle = args.case.vehicle()?;
    let r = propguard_train::eval::failure_rate(
        &airframe,
        &vehicle,
        health,
        &args.case.params(&policy)?,
        args.runs,
        args.seed,
        args.flight_s,
        &|| Box::new(policy.clone()),
    )?;
    println!(
        "failure rate {:.1} % ({}/{}) with {} motors (failed {:?}), vehicle {} (core believes {}); built-in FC alone {:.1} %; survivors' median error {:.2} m, yaw rate {:.1} rad/s",
        100.0 * r.failure_rate,
        r.failures,
        r.runs,
        r.motors,
        r.failed,
        r.vehicle,
        r.airframe,
        100.0 * r.baseline_fc_failure_rate,
        r.median_final_error_m,
        r.median_final_yaw_rate_rad_s
    );
    let json = serde_json::to_string(&r)?;
    if let Some(out) = &args.out {
        std::fs::write(out, format!("{json}\n"))?;
        let series = |name: &str, f: fn(&(f64, f64, f64)) -> f64| Series {
            name: name.into(),
            points: r.by_tilt.iter().map(|b| (b.0, 100.0 * f(b))).collect(),
        };
        let panel = Panel {
            title: format!(
                "failure rate, {} motors (failed {:?}), {} runs",
                r.motors, r.failed, r.runs
            ),
            x_label: "initial tilt (deg, 30° bins)".into(),
            y_label: "failure rate (%)".into(),
            series: vec![
                series(
                    match args.case.controller {
                        propguard_core::supervisor::Controller::Ppo => "PPO policy",
                        propguard_core::supervisor::Controller::ModelBased => "model-based controller",
                    },
                    |b| b.1,
                ),
                series("built-in FC alone", |b| b.2),
            ],
        };
        plot_or_warn(&out.with_extension("png"), &[panel]);
        if !r.by_parameter.is_empty() {
            let title = format!(
                "failure rate, {} motors (failed {:?}), {} vehicles",
                r.motors, r.failed, r.runs
            );
            let panels = propguard_train::vehicle::breakdown_panels(
                &title,
                "failure rate (%)",
                100.0,
                &r.by_parameter,
            );
            plot_grid_or_warn(&out.with_extension("by-parameter.png"), &panels, 3);
        }
    }
    println!("{json}");
    Ok(())
}

fn load_policy(
    path: Option<&PathBuf>,
    motors: u8,
    health: MotorHealth,
) -> anyhow::Result<propguard_train::onnx::PolicyFile> {
    let path = path
        .cloned()
        .unwrap_or_else(|| PathBuf::from(format!("onnx/policy_{motors}.onnx")));
    let policy = propguard_train::onnx::PolicyFile::read(&path)?;
    anyhow::ensure!(
        policy.mlp.outputs() == health.working_count(),
        "{}: the policy has {} outputs but {} motors work",
        path.display(),
        policy.mlp.outputs(),
        health.working_count()
    );
    Ok(policy)
}

/// `eval tracking --runs N`: the spread over take-off headings, JSON + PNG.
fn eval_tracking_spread(args: &TrackingArgs) -> anyhow::Result<()> {
    let (airframe, health, policy) = args.case.resolve()?;
    let r = propguard_train::eval::tracking_spread(
        &airframe,
        &args.case.vehicle()?,
        health,
        &args.case.params(&policy)?,
        step_ned_m(&args.step_ne_m)?,
        args.runs as usize,
        args.seed,
        &|| Box::new(policy.clone()),
    )?;
    let within = match (r.within_target, r.target_m) {
        (Some(n), Some(t)) => format!(
            ", {n} of {} within the target {:.1} / {:.1} / {:.1} m",
            r.survived, t[0], t[1], t[2]
        ),
        _ => String::new(),
    };
    println!(
        "tracking spread with {} motors (failed {:?}), step {:?} m NED, {} headings (seed {}): {} survived; \
         max error median / p90 / max: x {:.2} / {:.2} / {:.2}, y {:.2} / {:.2} / {:.2}, z {:.2} / {:.2} / {:.2} m; \
         hold along the step at the step {:+.2} to {:+.2} m{within}",
        r.motors,
        r.failed,
        r.step_ned_m,
        r.runs,
        r.seed,
        r.survived,
        r.max_err_x_m.median,
        r.max_err_x_m.p90,
        r.max_err_x_m.max,
        r.max_err_y_m.median,
        r.max_err_y_m.p90,
        r.max_err_y_m.max,
        r.max_err_z_m.median,
        r.max_err_z_m.p90,
        r.max_err_z_m.max,
        r.along_step_at_step_m.min,
        r.along_step_at_step_m.max,
    );
    let json = serde_json::to_string(&r)?;
    if let Some(out) = &args.out {
        std::fs::write(out, format!("{json}\n"))?;
        let mut by_heading: Vec<&propguard_train::eval::Tracking> =
            r.flights.iter().filter(|f| f.survived).collect();
        by_heading.sort_by(|a, b| a.heading_rad.total_cmp(&b.heading_rad));
        let series = |name: &str, f: fn(&propguard_train::eval::Tracking) -> f64| Series {
            name: name.into(),
            points: by_heading
                .iter()
                .map(|t| (t.heading_rad.to_degrees(), f(t)))
                .collect(),
        };
        let mut errors = vec![
            series("max |error| x", |t| t.max_err_x_m),
            series("max |error| y", |t| t.max_err_y_m),
            series("max |error| z", |t| t.max_err_z_m),
            series("hold along the step at the step", |t| t.along_step_at_step_m),
        ];
        if let Some(t) = r.target_m {
            let flat = |name: &str, v: f64| Series {
                name: name.into(),
                points: vec![(-180.0, v), (180.0, v)],
            };
            errors.push(flat("target x", t[0]));
            errors.push(flat("target y", t[1]));
            errors.push(flat("target z", t[2]));
        }
        let panels = [Panel {
            title: format!(
                "tracking over {} take-off headings, {} motors (failed {:?}), {} of {} survived",
                r.runs, r.motors, r.failed, r.survived, r.runs
            ),
            x_label: "heading before take-off (deg)".into(),
            y_label: "m".into(),
            series: errors,
        }];
        plot_or_warn(&out.with_extension("png"), &panels);
    }
    println!("{json}");
    Ok(())
}

pub(crate) fn eval_tracking(args: &TrackingArgs) -> anyhow::Result<()> {
    use std::fmt::Write as _;
    let heading_rad = heading_rad(args.heading_deg)?;
    if args.runs > 1 {
        return eval_tracking_spread(args);
    }
    let (airframe, health, policy) = args.case.resolve()?;
    let mut csv = String::from("t_s,x_m,y_m,z_m,target_x_m,target_y_m,target_z_m,yaw_rate_rad_s\n");
    let scenario = propguard_train::eval::StepScenario {
        step_ned_m: step_ned_m(&args.step_ne_m)?,
        heading_rad,
        seed: args.seed,
    };
    let truth = args.case.vehicle()?.vehicle(&airframe, args.seed, 0)?.0;
    let r = propguard_train::eval::tracking(
        &airframe,
        &truth,
        health,
        &args.case.params(&policy)?,
        &scenario,
        Box::new(policy),
        |t, p, g, w| {
            let _ = writeln!(csv, "{t:.2},{},{},{},{},{},{},{w}", p.x, p.y, p.z, g.x, g.y, g.z);
        },
    )?;
    println!(
        "tracking with {} motors (failed {:?}), step {:?} m NED: max error x {:.2} y {:.2} z {:.2} m, max yaw rate {:.1} rad/s, {}",
        r.motors,
        r.failed,
        r.step_ned_m,
        r.max_err_x_m,
        r.max_err_y_m,
        r.max_err_z_m,
        r.max_yaw_rate_rad_s,
        if r.survived { "survived" } else { "CRASHED" }
    );
    let json = serde_json::to_string(&r)?;
    if let Some(out) = &args.out {
        std::fs::write(out, format!("{json}\n"))?;
        std::fs::write(out.with_extension("csv"), &csv)?;
        let rows: Vec<Vec<f64>> = csv
            .lines()
            .skip(1)
            .map(|l| l.split(',').filter_map(|v| v.parse().ok()).collect())
            .collect();
        let col = |c: usize, name: &str| Series {
            name: name.into(),
            points: rows.iter().map(|r| (r[0], r[c])).collect(),
        };
        let panels = [
            Panel {
                title: format!(
                    "tracking, {} motors (failed {:?}): position NED",
                    r.motors, r.failed
                ),
                x_label: "t (s)".into(),
                y_label: "m".into(),
                series: {
                    let mut s = vec![col(1, "x"), col(2, "y"), col(3, "z")];
                    if r.step_ned_m[0] != 0.0 {
                        s.push(col(4, "target x"));
                    }
                    s.extend([col(5, "target y"), col(6, "target z")]);
                    s
                },
            },
            Panel {
                title: "yaw rate".into(),
                x_label: "t (s)".into(),
                y_label: "rad/s".into(),
                series: vec![col(7, "r")],
            },
        ];
        plot_or_warn(&out.with_extension("png"), &panels);
    }
    println!("{json}");
    Ok(())
}
