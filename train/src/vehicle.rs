//! Which vehicle an evaluation flies, apart from the one the decision core
//! believes: `--vehicle nominal|envelope|FILE.toml` (DESIGN.md).
//!
//! The decision core is always given `--airframe` (the daemon's
//! `airframe`), as on a real vehicle; the simulator flies the vehicle of
//! this module: the same airframe (`nominal`), one drawn per run from that
//! airframe's envelope ([`propguard_core::envelope`]), or a user's own file.
//! [`breakdown`] bins a campaign's outcomes by each drawn parameter.

use propguard_core::envelope::{Envelope, VehicleDraw, PARAMETER_NAMES};
use propguard_core::Airframe;
use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// The simulated vehicle of an evaluation.
#[derive(Debug, Clone, PartialEq)]
pub enum VehicleSpec {
    /// The airframe the decision core believes.
    Nominal,
    /// Drawn per run from the believed airframe's envelope.
    Envelope,
    /// One airframe for every run, read from a file or a preset name.
    Fixed {
        /// What the user wrote.
        name: String,
        /// The airframe.
        airframe: Box<Airframe>,
    },
}

impl VehicleSpec {
    /// `nominal`, `envelope`, a preset name or a path to an airframe TOML.
    pub fn parse(s: &str) -> anyhow::Result<VehicleSpec> {
        Ok(match s {
            "nominal" => VehicleSpec::Nominal,
            "envelope" => VehicleSpec::Envelope,
            other => VehicleSpec::Fixed {
                name: other.to_string(),
                airframe: Box::new(
                    Airframe::resolve(other)
                        .map_err(|e| anyhow::anyhow!("--vehicle {other}: {e} (or `nominal`, `envelope`)"))?,
                ),
            },
        })
    }

    /// How results name it.
    pub fn label(&self) -> String {
        match self {
            VehicleSpec::Nominal => "nominal".into(),
            VehicleSpec::Envelope => "envelope".into(),
            VehicleSpec::Fixed { name, .. } => name.clone(),
        }
    }

    /// Whether each run flies a vehicle of its own.
    pub fn is_drawn(&self) -> bool {
        matches!(self, VehicleSpec::Envelope)
    }

    /// The vehicle of run `run` of a campaign seeded `seed`, and what it
    /// differs from `believed` by. Runs draw from their own stream: a
    /// campaign's initial states and noise are the same for every `--vehicle`.
    pub fn vehicle(
        &self,
        believed: &Airframe,
        seed: u64,
        run: usize,
    ) -> anyhow::Result<(Airframe, VehicleDraw)> {
        match self {
            VehicleSpec::Nominal => Ok((believed.clone(), VehicleDraw::between(believed, believed))),
            VehicleSpec::Fixed { airframe, .. } => Ok((
                airframe.as_ref().clone(),
                VehicleDraw::between(believed, airframe),
            )),
            VehicleSpec::Envelope => {
                let mut rng = ChaCha8Rng::seed_from_u64(vehicle_seed(seed, run));
                Ok(believed.envelope().draw(believed, &mut || rng.gen::<f64>())?)
            }
        }
    }

    /// The vehicles of runs `0..runs`.
    pub fn vehicles(
        &self,
        believed: &Airframe,
        seed: u64,
        runs: usize,
    ) -> anyhow::Result<Vec<(Airframe, VehicleDraw)>> {
        (0..runs).map(|i| self.vehicle(believed, seed, i)).collect()
    }
}

/// The seed of run `run`'s vehicle: its own stream of the campaign's seed.
pub fn vehicle_seed(seed: u64, run: usize) -> u64 {
    propguard_sitl::BatchSim::vehicle_seed(seed ^ 0x0E4E_10BE_0F1E_E7A1, run)
}

/// One bin of one parameter.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Bin {
    /// Lower edge.
    pub lo: f64,
    /// Upper edge.
    pub hi: f64,
    /// Exposure in the bin: runs, or hours for false alarms.
    pub exposure: f64,
    /// Events in the bin: failures, or false alarms.
    pub events: usize,
    /// events / exposure (NaN when the bin is empty).
    pub rate: f64,
}

/// A campaign's outcomes binned by one drawn parameter.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ParameterBins {
    /// One of [`PARAMETER_NAMES`].
    pub parameter: &'static str,
    /// Equal-width bins over the envelope's range of it.
    pub bins: Vec<Bin>,
}

/// Bin `outcomes` (each run's draw, exposure and events) by every parameter
/// of `envelope` into `bins` equal-width bins. A degenerate range (a
/// parameter the envelope does not vary) gives one bin.
pub fn breakdown(
    envelope: &Envelope,
    outcomes: &[(VehicleDraw, f64, usize)],
    bins: usize,
) -> Vec<ParameterBins> {
    (0..PARAMETER_NAMES.len())
        .map(|p| {
            let [lo, hi] = envelope.parameter_range(p);
            let n = if hi > lo { bins.max(1) } else { 1 };
            let width = (hi - lo) / n as f64;
            let mut acc = vec![(0.0, 0usize); n];
            for (draw, exposure, events) in outcomes {
                let v = draw.parameters()[p];
                let i = if width > 0.0 {
                    (((v - lo) / width).floor().max(0.0) as usize).min(n - 1)
                } else {
                    0
                };
                acc[i].0 += exposure;
                acc[i].1 += events;
            }
            ParameterBins {
                parameter: PARAMETER_NAMES[p],
                bins: acc
                    .into_iter()
                    .enumerate()
                    .map(|(i, (exposure, events))| Bin {
                        lo: lo + width * i as f64,
                        hi: if n == 1 { hi } else { lo + width * (i + 1) as f64 },
                        exposure,
                        events,
                        rate: if exposure > 0.0 {
                            events as f64 / exposure
                        } else {
                            f64::NAN
                        },
                    })
                    .collect(),
            }
        })
        .collect()
}

/// The panels of a PNG of `by_parameter` (three to a row,
/// [`crate::plot::grid_plots`]): one per parameter, the rate (× `scale`,
/// labelled `y_label`) against the bin centre.
pub fn breakdown_panels(
    title: &str,
    y_label: &str,
    scale: f64,
    by_parameter: &[ParameterBins],
) -> Vec<crate::plot::Panel> {
    by_parameter
        .iter()
        .map(|p| crate::plot::Panel {
            title: p.parameter.to_string(),
            x_label: p.parameter.to_string(),
            y_label: y_label.to_string(),
            series: vec![crate::plot::Series {
                name: title.to_string(),
                points: p
                    .bins
                    .iter()
                    .filter(|b| b.rate.is_finite())
                    .map(|b| (0.5 * (b.lo + b.hi), scale * b.rate))
                    .collect(),
            }],
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_envelope_draws_differ_per_run_and_repeat_per_seed() {
        let paper = Airframe::paper();
        let v = VehicleSpec::parse("envelope").unwrap();
        let a = v.vehicles(&paper, 1001, 4).unwrap();
        assert_eq!(a, v.vehicles(&paper, 1001, 4).unwrap());
        assert_ne!(a[0].0, a[1].0);
        assert_ne!(a[0].0, v.vehicle(&paper, 1002, 0).unwrap().0);
        assert!(a.iter().all(|(x, _)| *x != paper));
        let n = VehicleSpec::parse("nominal")
            .unwrap()
            .vehicle(&paper, 1001, 0)
            .unwrap();
        assert_eq!(n.0, paper);
        assert_eq!(n.1.parameters()[0], 1.0);
    }

    #[test]
    fn a_vehicle_file_is_flown_as_written_and_bad_names_are_errors() {
        let dir = std::env::temp_dir().join(format!("propguard-vehicle-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("heavy.toml");
        let mut heavy = Airframe::paper();
        heavy.mass_kg = 0.5;
        std::fs::write(&path, toml::to_string(&heavy).unwrap()).unwrap();
        let v = VehicleSpec::parse(path.to_str().unwrap()).unwrap();
        let (a, d) = v.vehicle(&Airframe::paper(), 1, 7).unwrap();
        assert_eq!(a.mass_kg, 0.5);
        assert!((d.mass_scale - 1.25).abs() < 1e-12);
        let err = VehicleSpec::parse("no-such-vehicle").unwrap_err().to_string();
        assert!(err.contains("--vehicle no-such-vehicle"), "{err}");
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn breakdown_puts_each_run_in_the_bin_of_its_parameter() {
        let e = Envelope::DESIGN;
        let mut light = VehicleDraw::NOMINAL;
        light.mass_scale = 0.81;
        let mut heavy = VehicleDraw::NOMINAL;
        heavy.mass_scale = 1.19;
        let b = breakdown(&e, &[(light, 1.0, 0), (heavy, 1.0, 1), (heavy, 1.0, 1)], 4);
        let mass = &b[0];
        assert_eq!(mass.parameter, "mass_scale");
        assert_eq!(mass.bins.len(), 4);
        assert_eq!((mass.bins[0].exposure, mass.bins[0].events), (1.0, 0));
        assert_eq!((mass.bins[3].exposure, mass.bins[3].events), (2.0, 2));
        assert!(mass.bins[1].rate.is_nan());
        assert!((mass.bins[0].lo - 0.8).abs() < 1e-12 && (mass.bins[3].hi - 1.2).abs() < 1e-12);
    }
}
