//! Recovery policies: ONNX MLPs run through ONNX Runtime (`ort`, loaded
//! dynamically: [`crate::ort_runtime`] says from where).
//!
//! Contract of a policy file (written by `propguard-train export`): input
//! `obs [N,18]` (layout v1, physical units; normalization is in the graph)
//! or `obs [N,18+h(3+k)]` (layout v1h, `history_steps = h`, the policy's
//! memory), output `action [N,k]`, metadata `kind = policy`,
//! `observation_layout = v1|v1h`,
//! `motors = k`, `health_mask` (the canonical failure it was trained for),
//! `airframe`, `action_scale_n`, `base_thrust_n`, `dt_s` (the control period;
//! the daemon checks it against `link.stream_hz`), and optionally
//! `action_delay_steps` and `pd_attitude_error`. [`OnnxPolicy::load`]
//! refuses a file whose shapes or metadata disagree with what the daemon
//! expects, with an error naming the field — before any MAVLink traffic.

use std::path::{Path, PathBuf};

use propguard_core::control::AttitudeError;
use propguard_core::motors::MotorHealth;
use propguard_core::observation::{
    history_steps_from_metadata, input_len, layout_id, HISTORY_STEPS_KEY, MAX_HISTORY_STEPS,
};
pub use propguard_core::policy::{CaseError, InferenceError, Policies, PolicyInfo, PolicyModel};
use propguard_core::Airframe;

/// A model that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// ONNX Runtime could not be loaded.
    #[error("ONNX Runtime `{path}`: {reason} (set models.ort_lib or ORT_DYLIB_PATH; scripts/ort-path.sh prints the repository's)")]
    Runtime {
        /// The library tried.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// The file is missing or not a model.
    #[error("model {path}: {reason}")]
    File {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// A metadata field or shape disagrees with what is expected.
    #[error("model {path}: `{field}` is {found}, expected {expected}")]
    Mismatch {
        /// The file.
        path: PathBuf,
        /// Which field (metadata key, `input`, `output`).
        field: String,
        /// What the file says.
        found: String,
        /// What the daemon needs.
        expected: String,
    },
    /// The policy's canonical case does not map onto the airframe's cases.
    #[error(transparent)]
    Case(#[from] CaseError),
    /// Inference failed or produced non-finite numbers.
    #[error(transparent)]
    Inference(#[from] InferenceError),
}

pub use crate::ort_runtime::init_runtime;

/// `path` as an ONNX Runtime session on one thread.
pub(crate) fn open_session(path: &Path) -> Result<ort::session::Session, ModelError> {
    if !path.is_file() {
        return Err(file_error(path, "no such file"));
    }
    let env = init_runtime(None)?;
    ort::session::Session::builder(&env)
        .and_then(|b| b.with_intra_threads(1).map_err(Into::into))
        .and_then(|mut b| b.commit_from_file(path))
        .map_err(|e| file_error(path, e))
}

/// `path` cannot be used as a model.
pub(crate) fn file_error(path: &Path, reason: impl std::fmt::Display) -> ModelError {
    ModelError::File {
        path: path.to_path_buf(),
        reason: reason.to_string(),
    }
}

/// `field` of `path` is `found`, not `expected`.
pub(crate) fn mismatch(path: &Path, field: &str, found: String, expected: String) -> ModelError {
    ModelError::Mismatch {
        path: path.to_path_buf(),
        field: field.into(),
        found,
        expected,
    }
}

/// Metadata `key` of `path` (`value`) must be `expected`.
pub(crate) fn require(
    value: Option<String>,
    path: &Path,
    key: &str,
    expected: &str,
) -> Result<(), ModelError> {
    match value {
        Some(v) if v == expected => Ok(()),
        other => Err(mismatch(
            path,
            key,
            other.unwrap_or_else(|| "missing".into()),
            expected.into(),
        )),
    }
}

/// A policy in ONNX Runtime (one intra-op thread: batch 1 is latency-bound).
#[derive(Debug)]
pub struct OnnxPolicy {
    session: ort::session::Session,
    info: PolicyInfo,
}

/// Names and dimensions of a model's inputs or outputs, for an error message.
pub(crate) fn describe(outlets: &[ort::value::Outlet]) -> String {
    format!(
        "{:?}",
        outlets
            .iter()
            .map(|o| (o.name().to_string(), dims_of(o)))
            .collect::<Vec<_>>()
    )
}

/// The dimensions of a model input or output (None: not a tensor).
pub(crate) fn dims_of(outlet: &ort::value::Outlet) -> Option<Vec<i64>> {
    outlet.dtype().tensor_shape().map(|s| s.iter().copied().collect())
}

impl OnnxPolicy {
    /// Load `path` and check it is a `motors`-motor layout-v1 policy for `airframe`.
    pub fn load(path: &Path, motors: usize, airframe: &Airframe) -> Result<OnnxPolicy, ModelError> {
        let mismatch = |field: &str, found: String, expected: String| mismatch(path, field, found, expected);
        let session = open_session(path)?;
        let meta = session.metadata().map_err(|e| file_error(path, e))?;
        let get = |key: &str| meta.custom(key);
        let want = |key: &str, expected: &str| require(get(key), path, key, expected);
        want("kind", "policy")?;
        let named = get(HISTORY_STEPS_KEY);
        let history_steps = history_steps_from_metadata(named.as_deref()).ok_or_else(|| {
            mismatch(
                HISTORY_STEPS_KEY,
                named.clone().unwrap_or_default(),
                format!("0..={MAX_HISTORY_STEPS} past steps"),
            )
        })?;
        want("observation_layout", layout_id(history_steps))?;
        want("motors", &motors.to_string())?;
        want("airframe", &airframe.name)?;
        let canonical = get("health_mask")
            .and_then(|m| m.parse::<u8>().ok())
            .and_then(MotorHealth::from_mask)
            .filter(|h| h.working_count() == motors)
            .ok_or_else(|| {
                mismatch(
                    "health_mask",
                    get("health_mask").unwrap_or_else(|| "missing".into()),
                    format!("a mask with {motors} working motors"),
                )
            })?;
        let positive = |key: &str, what: &str| {
            get(key)
                .and_then(|v| v.parse::<f64>().ok())
                .filter(|v| v.is_finite() && *v > 0.0)
                .ok_or_else(|| mismatch(key, get(key).unwrap_or_else(|| "missing".into()), what.into()))
        };
        let action_scale_n = positive("action_scale_n", "a positive number")?;
        let dt_s = positive("dt_s", "the control period in seconds")?;
        let action_delay_steps = match get("action_delay_steps") {
            None => 0,
            Some(v) => v
                .parse::<u32>()
                .ok()
                .filter(|d| *d <= 10)
                .ok_or_else(|| mismatch("action_delay_steps", v, "0..=10 control periods".into()))?,
        };
        let named = get(AttitudeError::METADATA_KEY);
        let attitude_error = AttitudeError::from_metadata(named.as_deref()).ok_or_else(|| {
            mismatch(
                AttitudeError::METADATA_KEY,
                named.unwrap_or_default(),
                "rotation_vector or tilt".into(),
            )
        })?;
        let expected_base = airframe.weight_n() / motors as f64;
        if let Some(base) = get("base_thrust_n").and_then(|v| v.parse::<f64>().ok()) {
            if (base - expected_base).abs() > 1e-6 * expected_base.max(1.0) {
                return Err(mismatch(
                    "base_thrust_n",
                    base.to_string(),
                    format!("{expected_base} (airframe {})", airframe.name),
                ));
            }
        }
        let commit = get("commit");
        let shaping = propguard_core::shown_target::TargetShaping::from_metadata(get).map_err(|e| {
            mismatch(
                e.key,
                e.found,
                "a finite number >= 0, with every shaping_* key".into(),
            )
        })?;
        drop(meta);
        let inputs = session.inputs();
        let outputs = session.outputs();
        let width = input_len(history_steps, motors);
        let input_ok = inputs.len() == 1
            && inputs[0].name() == "obs"
            && dims_of(&inputs[0]).is_some_and(|d| d.len() == 2 && d[1] == width as i64);
        if !input_ok {
            return Err(mismatch(
                "input",
                describe(inputs),
                format!("one input `obs` [N,{width}] ({history_steps} past steps)"),
            ));
        }
        let output_ok = outputs.len() == 1
            && outputs[0].name() == "action"
            && dims_of(&outputs[0]).is_some_and(|d| d.len() == 2 && d[1] == motors as i64);
        if !output_ok {
            return Err(mismatch(
                "output",
                describe(outputs),
                format!("one output `action` [N,{motors}]"),
            ));
        }
        let info = PolicyInfo {
            path: path.to_path_buf(),
            motors,
            canonical,
            action_scale_n,
            action_delay_steps,
            attitude_error,
            dt_s,
            history_steps,
            airframe: airframe.name.clone(),
            commit,
            shaping,
        };
        // Prove the map exists for the canonical case (it always does; a bad mask fails here).
        info.action_map(airframe, canonical)?;
        Ok(OnnxPolicy { session, info })
    }
}

impl PolicyModel for OnnxPolicy {
    fn info(&self) -> &PolicyInfo {
        &self.info
    }

    fn act(&mut self, obs: &[f32], out: &mut [f32]) -> Result<(), InferenceError> {
        let err = |e: ort::Error| InferenceError(e.to_string());
        let input = ort::value::TensorRef::from_array_view(([1usize, obs.len()], obs)).map_err(err)?;
        let outputs = self.session.run(ort::inputs!["obs" => input]).map_err(err)?;
        let (_, values) = outputs["action"].try_extract_tensor::<f32>().map_err(err)?;
        if values.len() != out.len() {
            return Err(InferenceError(format!(
                "{} outputs, expected {}",
                values.len(),
                out.len()
            )));
        }
        if values.iter().any(|v| !v.is_finite()) {
            return Err(InferenceError("non-finite action".into()));
        }
        out.copy_from_slice(values);
        Ok(())
    }
}

/// Load the policies of `models`: the 4-motor one when `need_four` (engage
/// `always`), else if present; with `fly_three_and_two` (the PPO
/// controller) the 3-motor one, required, and the 2-motor one if present.
pub fn load_policies(
    models: &crate::config::ModelsConfig,
    airframe: &Airframe,
    need_four: bool,
    fly_three_and_two: bool,
) -> Result<Policies, ModelError> {
    if !need_four && !fly_three_and_two {
        return Ok(Policies::default());
    }
    init_runtime(models.ort_lib.as_deref())?;
    let load = |motors: usize, required: bool| -> Result<Option<Box<dyn PolicyModel>>, ModelError> {
        if motors < 4 && !fly_three_and_two {
            return Ok(None);
        }
        let path = models.policy_path(motors);
        if !required && !path.exists() {
            tracing::warn!(path = %path.display(), motors, "no policy file: this case is not served");
            return Ok(None);
        }
        Ok(Some(Box::new(OnnxPolicy::load(&path, motors, airframe)?)))
    };
    Ok(Policies {
        four: load(4, need_four)?,
        three: load(3, true)?,
        two: load(2, false)?,
    })
}
