//! LSTM fault detectors: ONNX models run through ONNX Runtime, one window per
//! tick, behind core's [`WindowClassifier`].
//!
//! Contract of a detector file (written by `propguard-train detector train`):
//! input `window [N, T, F]` (physical units, oldest tick first;
//! normalization is in the graph), outputs `logits [N, C]` and
//! `probabilities [N, C]`; metadata `kind = detector`, `stage` (`4to3` |
//! `3to2`), `observation_layout` (a [`FeatureLayout`] id), `window_steps`,
//! `debounce_threshold`, `debounce_ticks` (chosen on validation flights),
//! `airframe`. [`OnnxDetector::load`] refuses a file that disagrees, naming
//! the field.

use std::path::{Path, PathBuf};

use propguard_core::detect::window::classes_for;
use propguard_core::detect::{DebounceConfig, FeatureLayout, Stage, WindowClassifier};
use propguard_core::motors::Motor;
use propguard_core::Airframe;

use crate::policy::{
    describe, dims_of, file_error, mismatch, open_session, require, InferenceError, ModelError,
};

/// What a detector file declares.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectorInfo {
    /// The file.
    pub path: PathBuf,
    /// `4to3` or `3to2`.
    pub stage: String,
    /// Features per tick.
    pub layout: FeatureLayout,
    /// Window (ticks).
    pub steps: usize,
    /// Tick period the rows were recorded at (s).
    pub dt_s: f64,
    /// Classes.
    pub classes: usize,
    /// The debounce chosen on validation flights.
    pub debounce: DebounceConfig,
    /// Training commit, if recorded.
    pub commit: Option<String>,
    /// The agreement rule chosen for this model (`fusion_*` metadata;
    /// `supervisor.detector = "fused"`), if recorded.
    pub fusion: Option<propguard_core::detect::agreement::AgreementRule>,
}

/// An ONNX LSTM detector (batch 1, one thread).
#[derive(Debug)]
pub struct OnnxDetector {
    session: ort::session::Session,
    info: DetectorInfo,
}

impl OnnxDetector {
    /// Load `path` as the `stage` (`4to3` | `3to2`) detector for `airframe`.
    pub fn load(path: &Path, stage: &str, airframe: &Airframe) -> Result<OnnxDetector, ModelError> {
        let mismatch = |field: &str, found: String, expected: String| mismatch(path, field, found, expected);
        let session = open_session(path)?;
        let meta = session.metadata().map_err(|e| file_error(path, e))?;
        let get = |key: &str| meta.custom(key);
        let want = |key: &str, expected: &str| require(get(key), path, key, expected);
        want("kind", "detector")?;
        want("stage", stage)?;
        want("airframe", &airframe.name)?;
        let layout_id = get("observation_layout").unwrap_or_else(|| "missing".into());
        let layout = FeatureLayout::from_id(&layout_id).ok_or_else(|| {
            mismatch(
                "observation_layout",
                layout_id.clone(),
                "v1 or v1+motor_commands".into(),
            )
        })?;
        let number = |key: &str, what: &str| -> Result<f64, ModelError> {
            let v = get(key).unwrap_or_else(|| "missing".into());
            v.parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| mismatch(key, v, what.into()))
        };
        let steps = number("window_steps", "a window length in ticks (1..=1000)")?;
        if !(1.0..=1000.0).contains(&steps) || steps.fract() != 0.0 {
            return Err(mismatch("window_steps", steps.to_string(), "1..=1000".into()));
        }
        let steps = steps as usize;
        let dt_s = number("dt_s", "the tick period in seconds")?;
        if dt_s <= 0.0 {
            return Err(mismatch(
                "dt_s",
                dt_s.to_string(),
                "a positive number of seconds".into(),
            ));
        }
        let threshold = number("debounce_threshold", "a number")?;
        let ticks = number("debounce_ticks", "1..=50")?;
        if !(1.0..=50.0).contains(&ticks) {
            return Err(mismatch("debounce_ticks", ticks.to_string(), "1..=50".into()));
        }
        let probe_stage = match stage {
            "4to3" => Stage::FourToThree,
            _ => Stage::ThreeToTwo {
                first_failed: Motor::M1,
            },
        };
        let classes = classes_for(probe_stage);
        let commit = get("commit");
        let fusion = propguard_core::detect::agreement::AgreementRule::from_metadata(get)
            .map_err(|e| mismatch(e.key, e.found, "a threshold, with every fusion_* key".into()))?;
        drop(meta);
        let inputs = session.inputs();
        let input_ok = inputs.len() == 1
            && inputs[0].name() == "window"
            && dims_of(&inputs[0])
                .is_some_and(|d| d.len() == 3 && d[1] == steps as i64 && d[2] == layout.width() as i64);
        if !input_ok {
            return Err(mismatch(
                "input",
                describe(inputs),
                format!("one input `window` [N,{steps},{}]", layout.width()),
            ));
        }
        let outputs = session.outputs();
        let output_ok = outputs.iter().any(|o| {
            o.name() == "logits" && dims_of(o).is_some_and(|d| d.len() == 2 && d[1] == classes as i64)
        });
        if !output_ok {
            return Err(mismatch(
                "output",
                describe(outputs),
                format!("an output `logits` [N,{classes}]"),
            ));
        }
        Ok(OnnxDetector {
            session,
            info: DetectorInfo {
                path: path.to_path_buf(),
                stage: stage.into(),
                layout,
                steps,
                dt_s,
                classes,
                debounce: DebounceConfig {
                    threshold,
                    ticks: ticks as u32,
                },
                commit,
                fusion,
            },
        })
    }

    /// What the file declares.
    pub fn info(&self) -> &DetectorInfo {
        &self.info
    }
}

impl WindowClassifier for OnnxDetector {
    type Error = ModelError;

    fn classes(&self) -> usize {
        self.info.classes
    }

    fn logits(&mut self, window: &[f32], logits: &mut [f32]) -> Result<(), ModelError> {
        let err = |e: ort::Error| ModelError::Inference(InferenceError(e.to_string()));
        let shape = [1usize, self.info.steps, self.info.layout.width()];
        if window.len() != shape[1] * shape[2] || logits.len() != self.info.classes {
            return Err(ModelError::Inference(InferenceError(format!(
                "window of {} numbers for a [{}×{}] model",
                window.len(),
                shape[1],
                shape[2]
            ))));
        }
        let input = ort::value::TensorRef::from_array_view((shape, window)).map_err(err)?;
        let outputs = self.session.run(ort::inputs!["window" => input]).map_err(err)?;
        let (_, values) = outputs["logits"].try_extract_tensor::<f32>().map_err(err)?;
        if values.len() != logits.len() || values.iter().any(|v| !v.is_finite()) {
            return Err(ModelError::Inference(InferenceError(
                "logits of the wrong size or not finite".into(),
            )));
        }
        logits.copy_from_slice(values);
        Ok(())
    }
}
