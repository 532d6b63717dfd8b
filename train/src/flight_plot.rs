//! A picture of one SITL flight from its truth log: position against the
//! target, motor thrusts, body rates, with who had the motors and when a
//! motor was lost in the titles. `propguard-train flight-plot` and the demo
//! use it.

use std::path::Path;

use anyhow::Context;
use propguard_sitl::truth_log::{self, CommandSource, TruthRow};

use crate::plot::{line_plots, Panel, Series};

/// Rows kept per series (the log has one row per 2.5 ms physics step).
const MAX_POINTS: usize = 4000;

/// What the titles say about a flight.
#[derive(Debug, Clone, PartialEq)]
pub struct FlightFacts {
    /// (vehicle time, motor number) of each motor lost, in order.
    pub losses: Vec<(f64, u8)>,
    /// First vehicle time an override had the motors.
    pub override_from_s: Option<f64>,
    /// Vehicle time of the last row.
    pub end_s: f64,
}

/// Motor losses and the takeover, from the rows.
pub fn facts(rows: &[TruthRow]) -> FlightFacts {
    let mut losses = Vec::new();
    let mut mask = 0b1111u8;
    for r in rows {
        let lost = mask & !r.health_mask;
        for bit in 0..4u8 {
            if lost & (1 << bit) != 0 {
                losses.push((r.t_s, bit + 1));
            }
        }
        mask &= r.health_mask;
    }
    FlightFacts {
        losses,
        override_from_s: rows
            .iter()
            .find(|r| r.source == CommandSource::Override)
            .map(|r| r.t_s),
        end_s: rows.last().map_or(0.0, |r| r.t_s),
    }
}

/// Read `truth` and write the PNG `out`; `target_ned_m` is the position the
/// vehicle was asked to hold.
pub fn plot_flight(truth: &Path, out: &Path, target_ned_m: [f64; 3]) -> anyhow::Result<FlightFacts> {
    let file = std::fs::File::open(truth).with_context(|| format!("{}", truth.display()))?;
    let rows =
        truth_log::read(std::io::BufReader::new(file)).with_context(|| format!("{}", truth.display()))?;
    anyhow::ensure!(!rows.is_empty(), "{}: no rows", truth.display());
    let facts = facts(&rows);
    let step = rows.len().div_ceil(MAX_POINTS).max(1);
    let kept: Vec<&TruthRow> = rows.iter().step_by(step).collect();
    let series = |name: &str, f: &dyn Fn(&TruthRow) -> f64| Series {
        name: name.to_string(),
        points: kept.iter().map(|r| (r.t_s, f(r))).collect(),
    };
    let flat = |name: &str, v: f64| Series {
        name: name.to_string(),
        points: vec![(0.0, v), (facts.end_s, v)],
    };
    let lost: Vec<String> = facts
        .losses
        .iter()
        .map(|(t, m)| format!("M{m} lost at {t:.2} s"))
        .collect();
    let takeover = facts
        .override_from_s
        .map_or("the flight controller flew throughout".to_string(), |t| {
            format!("PropGuard has the motors from {t:.2} s")
        });
    let headline = if lost.is_empty() {
        "no motor lost".to_string()
    } else {
        lost.join(", ")
    };
    let panels = [
        Panel {
            title: format!("Position (NED) — {headline}"),
            x_label: "vehicle time (s)".into(),
            y_label: "m".into(),
            series: vec![
                series("north x", &|r| r.position_ned_m[0]),
                series("east y", &|r| r.position_ned_m[1]),
                series("altitude −z", &|r| -r.position_ned_m[2]),
                flat("target altitude", -target_ned_m[2]),
            ],
        },
        Panel {
            title: format!("Motor thrust — {takeover}"),
            x_label: "vehicle time (s)".into(),
            y_label: "N".into(),
            series: (0..4)
                .map(|i| series(&format!("M{}", i + 1), &|r| r.thrust_n[i]))
                .collect(),
        },
        Panel {
            title: "Body rates".into(),
            x_label: "vehicle time (s)".into(),
            y_label: "rad/s".into(),
            series: vec![
                series("p (roll)", &|r| r.rate_body_rad_s[0]),
                series("q (pitch)", &|r| r.rate_body_rad_s[1]),
                series("r (yaw)", &|r| r.rate_body_rad_s[2]),
            ],
        },
    ];
    line_plots(out, &panels)?;
    Ok(facts)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(t_s: f64, health_mask: u8, source: CommandSource) -> TruthRow {
        TruthRow {
            t_s,
            position_ned_m: [0.0, 0.0, -5.0],
            velocity_ned_m_s: [0.0; 3],
            rate_body_rad_s: [0.0; 3],
            thrust_n: [1.0; 4],
            command: [0.5; 4],
            health_mask,
            source,
        }
    }

    #[test]
    fn losses_and_the_takeover_are_found_in_order() {
        let rows = [
            row(0.0, 0b1111, CommandSource::Fc),
            row(10.0, 0b1110, CommandSource::Fc),
            row(10.03, 0b1110, CommandSource::Override),
            row(15.0, 0b1100, CommandSource::Override),
            row(20.0, 0b1100, CommandSource::Override),
        ];
        let f = facts(&rows);
        assert_eq!(f.losses, vec![(10.0, 1), (15.0, 2)]);
        assert_eq!(f.override_from_s, Some(10.03));
        assert_eq!(f.end_s, 20.0);
        let healthy = facts(&rows[..1]);
        assert!(healthy.losses.is_empty() && healthy.override_from_s.is_none());
    }
}
