//! The learning curve of `detector train`: one point per epoch, written
//! as CSV, JSON and a PNG after every epoch so that a run can be watched
//! (and compared) while it trains.

use std::path::Path;

use serde::{Deserialize, Serialize};

/// One epoch of the learning curve.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CurvePoint {
    /// Epoch (1-based).
    pub epoch: usize,
    /// Mean training loss.
    pub train_loss: f64,
    /// Training window accuracy.
    pub train_accuracy: f64,
    /// Validation loss.
    pub validation_loss: f64,
    /// Validation window accuracy.
    pub validation_accuracy: f64,
    /// Windows per second (forward + backward + Adam).
    pub windows_per_s: f64,
    /// Wall time so far (s).
    pub wall_s: f64,
}

pub(super) fn write_curve(dir: &Path, curve: &[CurvePoint]) -> anyhow::Result<()> {
    let mut csv = String::from(
        "epoch,train_loss,train_accuracy,validation_loss,validation_accuracy,windows_per_s,wall_s\n",
    );
    for p in curve {
        csv.push_str(&format!(
            "{},{},{},{},{},{},{}\n",
            p.epoch,
            p.train_loss,
            p.train_accuracy,
            p.validation_loss,
            p.validation_accuracy,
            p.windows_per_s,
            p.wall_s
        ));
    }
    std::fs::write(dir.join("curve.csv"), csv)?;
    std::fs::write(dir.join("curve.json"), serde_json::to_vec_pretty(curve)?)?;
    let series = |name: &str, f: fn(&CurvePoint) -> f64| crate::plot::Series {
        name: name.into(),
        points: curve.iter().map(|p| (p.epoch as f64, f(p))).collect(),
    };
    let panels = [
        crate::plot::Panel {
            title: "detector training: loss".into(),
            x_label: "epoch".into(),
            y_label: "cross-entropy".into(),
            series: vec![
                series("train", |p| p.train_loss),
                series("validation", |p| p.validation_loss),
            ],
        },
        crate::plot::Panel {
            title: "window accuracy".into(),
            x_label: "epoch".into(),
            y_label: "accuracy".into(),
            series: vec![
                series("train", |p| p.train_accuracy),
                series("validation", |p| p.validation_accuracy),
            ],
        },
    ];
    if let Err(e) = crate::plot::line_plots(&dir.join("curve.png"), &panels) {
        eprintln!("warning: no plot: {e}");
    }
    Ok(())
}
