//! Fault-detection datasets for the LSTM detectors: simulated flights
//! recorded tick by tick as feature rows ([`FeatureLayout`]) with the fault
//! time, and the windows sampled from them for training.
//!
//! Flights come from [`Scenario::fly`] (noise, gusts, ±5 % motor mismatch,
//! aggressive healthy manoeuvres; the built-in FC or a policy flying), so the
//! detector is trained on exactly the flights it is evaluated on — with other
//! seeds. A window ending at tick `e` is labelled with the state at `e`:
//! healthy (class 0) before the fault tick, the fault class from it on
//! (stage 4→3: class = motor number 1..4; stage 3→2: class 1).
//!
//! File format (written by hand: a header and one flat float array; no
//! serialization crate in the workspace handles 100 MB of f32 rows faster or
//! simpler): the bytes `PGDS1\n`, a u64 LE header length, the JSON header
//! ([`Header`]), then every flight's feature rows as f32 LE.

use std::io::{Read, Write};
use std::path::Path;

use anyhow::Context;
use propguard_core::detect::FeatureLayout;
use propguard_core::motors::Motor;
use rand::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::flights::{FlightSpec, Scenario, StageKind};

/// One recorded flight.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlightMeta {
    /// Who flew: "fc" or "policy".
    pub regime: String,
    /// Ticks recorded.
    pub ticks: usize,
    /// Fault time (s).
    pub fault_t_s: Option<f64>,
    /// First tick at or after the fault.
    pub fault_tick: Option<usize>,
    /// Motor lost at the fault (PX4 number).
    pub motor: Option<u8>,
    /// Motor lost before the flight (stage 3→2; PX4 number).
    pub first_failed: Option<u8>,
    /// Ticks at which the vehicle was airborne and the detector on, as runs `[from, to)`.
    pub airborne: Vec<(usize, usize)>,
    /// The lost motor's command at the fault.
    pub command_at_fault: Option<f64>,
    /// The flight's seed.
    pub seed: u64,
}

impl FlightMeta {
    /// Whether tick `k` is airborne (detector on).
    pub fn is_airborne(&self, k: usize) -> bool {
        self.airborne.iter().any(|&(a, b)| (a..b).contains(&k))
    }
}

/// The dataset header.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Header {
    /// Stage: "4to3" or "3to2".
    pub stage: String,
    /// Feature layout id.
    pub layout: String,
    /// Features per tick.
    pub width: usize,
    /// Airframe name.
    pub airframe: String,
    /// The command that made it.
    pub command: String,
    /// Flights, in file order.
    pub flights: Vec<FlightMeta>,
}

/// A dataset in memory.
#[derive(Debug, Clone)]
pub struct Dataset {
    /// Header.
    pub header: Header,
    /// Per flight, `ticks × width` features.
    pub features: Vec<Vec<f32>>,
}

/// Stage name in files and metadata.
pub fn stage_name(stage: StageKind) -> &'static str {
    match stage {
        StageKind::FourToThree => "4to3",
        StageKind::ThreeToTwo => "3to2",
    }
}

impl Dataset {
    /// The stage.
    pub fn stage(&self) -> anyhow::Result<StageKind> {
        match self.header.stage.as_str() {
            "4to3" => Ok(StageKind::FourToThree),
            "3to2" => Ok(StageKind::ThreeToTwo),
            s => anyhow::bail!("dataset stage {s:?}: expected 4to3 or 3to2"),
        }
    }

    /// The feature layout.
    pub fn layout(&self) -> anyhow::Result<FeatureLayout> {
        FeatureLayout::from_id(&self.header.layout)
            .with_context(|| format!("dataset layout {:?} unknown", self.header.layout))
    }

    /// Classes of its stage.
    pub fn classes(&self) -> anyhow::Result<usize> {
        Ok(match self.stage()? {
            StageKind::FourToThree => 5,
            StageKind::ThreeToTwo => 2,
        })
    }

    /// Label of the window of flight `f` ending at tick `end`.
    pub fn label(&self, f: usize, end: usize) -> u8 {
        let m = &self.header.flights[f];
        match (m.fault_tick, m.motor) {
            (Some(ft), Some(motor)) if end >= ft => match self.header.stage.as_str() {
                "3to2" => 1,
                _ => motor,
            },
            _ => 0,
        }
    }

    /// Load `paths` and merge them (same stage and layout) in order.
    pub fn load_all(paths: &[std::path::PathBuf]) -> anyhow::Result<Dataset> {
        let (first, rest) = paths.split_first().context("no dataset given")?;
        let mut ds = Dataset::load(first)?;
        for p in rest {
            ds.extend(Dataset::load(p)?)
                .with_context(|| format!("{}", p.display()))?;
        }
        Ok(ds)
    }

    /// Append flights of another dataset with the same stage and layout.
    pub fn extend(&mut self, other: Dataset) -> anyhow::Result<()> {
        anyhow::ensure!(
            other.header.stage == self.header.stage && other.header.layout == self.header.layout,
            "datasets differ in stage or layout"
        );
        self.header.flights.extend(other.header.flights);
        self.features.extend(other.features);
        Ok(())
    }

    /// Write to `path`.
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)?;
        }
        let file = std::fs::File::create(path).with_context(|| format!("{}", path.display()))?;
        let mut w = std::io::BufWriter::new(file);
        let header = serde_json::to_vec(&self.header)?;
        w.write_all(b"PGDS1\n")?;
        w.write_all(&(header.len() as u64).to_le_bytes())?;
        w.write_all(&header)?;
        for f in &self.features {
            for v in f {
                w.write_all(&v.to_le_bytes())?;
            }
        }
        w.flush()?;
        Ok(())
    }

    /// Read from `path`, checking the sizes.
    pub fn load(path: &Path) -> anyhow::Result<Dataset> {
        let mut bytes = Vec::new();
        std::fs::File::open(path)
            .and_then(|mut f| f.read_to_end(&mut bytes))
            .with_context(|| format!("dataset {}", path.display()))?;
        let bad = || anyhow::anyhow!("{}: not a PropGuard dataset (PGDS1)", path.display());
        let rest = bytes.strip_prefix(b"PGDS1\n").ok_or_else(bad)?;
        let (len, rest) = rest.split_at_checked(8).ok_or_else(bad)?;
        let len = u64::from_le_bytes(len.try_into()?) as usize;
        let (header, mut data) = rest.split_at_checked(len).ok_or_else(bad)?;
        let header: Header =
            serde_json::from_slice(header).with_context(|| format!("{}: header", path.display()))?;
        let mut features = Vec::with_capacity(header.flights.len());
        for (i, m) in header.flights.iter().enumerate() {
            let n = m.ticks * header.width * 4;
            let (chunk, tail) = data
                .split_at_checked(n)
                .with_context(|| format!("{}: truncated in flight {i}", path.display()))?;
            features.push(
                chunk
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect(),
            );
            data = tail;
        }
        anyhow::ensure!(
            data.is_empty(),
            "{}: {} trailing bytes",
            path.display(),
            data.len()
        );
        Ok(Dataset { header, features })
    }
}

/// Fly `specs` under `scenario` and record them.
pub fn record(
    scenario: &Scenario,
    specs: &[FlightSpec],
    layout: FeatureLayout,
    command: &str,
    bar: &indicatif::ProgressBar,
) -> anyhow::Result<Dataset> {
    let width = layout.width();
    let regime = match scenario.pilot {
        super::flights::Pilot::Fc => "fc",
        super::flights::Pilot::Policy(_) => "policy",
    };
    let flights: Vec<(FlightMeta, Vec<f32>)> = specs
        .par_iter()
        .map(|spec| {
            let mut features = Vec::new();
            let mut meta = FlightMeta {
                regime: regime.into(),
                ticks: 0,
                fault_t_s: spec.fault.map(|(t, _)| t),
                fault_tick: None,
                motor: spec.fault.map(|(_, m)| m.number()),
                first_failed: spec.first_failed.map(Motor::number),
                airborne: Vec::new(),
                command_at_fault: None,
                seed: spec.seed,
            };
            let mut row = vec![0.0f32; width];
            let mut run: Option<usize> = None;
            scenario.fly(spec, &scenario.pilot, |tick| {
                let k = meta.ticks;
                let t_s = tick.t.as_secs_f64();
                if let Some((f, m)) = spec.fault {
                    if meta.fault_tick.is_none() && t_s >= f {
                        meta.fault_tick = Some(k);
                        meta.command_at_fault = Some(tick.command[m.index()]);
                    }
                }
                match (tick.input.airborne, run) {
                    (true, None) => run = Some(k),
                    (false, Some(a)) => {
                        meta.airborne.push((a, k));
                        run = None;
                    }
                    _ => {}
                }
                layout.write(&tick.observation, &tick.command, &mut row);
                features.extend_from_slice(&row);
                meta.ticks += 1;
                true
            })?;
            if let Some(a) = run {
                meta.airborne.push((a, meta.ticks));
            }
            bar.inc(1);
            Ok((meta, features))
        })
        .collect::<anyhow::Result<_>>()?;
    let (metas, features) = flights.into_iter().unzip();
    Ok(Dataset {
        header: Header {
            stage: stage_name(scenario.stage).into(),
            layout: layout.id().into(),
            width,
            airframe: scenario.nominal.name.clone(),
            command: command.into(),
            flights: metas,
        },
        features,
    })
}

/// One training window: flight, last tick, label.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WindowRef {
    /// Flight index.
    pub flight: u32,
    /// Last tick of the window.
    pub end: u32,
    /// Class.
    pub label: u8,
}

/// How windows are drawn from the flights.
#[derive(Debug, Clone, Copy)]
pub struct Sampling {
    /// Window length (ticks).
    pub steps: usize,
    /// Windows ending in the first this-many ticks after a fault (all of them).
    pub post_fault_ticks: usize,
    /// Healthy windows ending in the this-many ticks before a fault (all of them: the hard negatives).
    pub pre_fault_ticks: usize,
    /// Random healthy windows per failure flight (before the fault).
    pub healthy_per_failure_flight: usize,
    /// Random windows per healthy flight.
    pub healthy_per_healthy_flight: usize,
}

/// Sample the training windows of `flights` (indices into `ds`).
pub fn sample_windows(ds: &Dataset, flights: &[usize], s: &Sampling, rng: &mut impl Rng) -> Vec<WindowRef> {
    let mut out = Vec::new();
    let push = |out: &mut Vec<WindowRef>, f: usize, e: usize| {
        let m = &ds.header.flights[f];
        if e + 1 >= s.steps && e < m.ticks && m.is_airborne(e) {
            out.push(WindowRef {
                flight: f as u32,
                end: e as u32,
                label: ds.label(f, e),
            });
        }
    };
    for &f in flights {
        let m = &ds.header.flights[f];
        let first = s.steps.saturating_sub(1);
        match m.fault_tick {
            Some(ft) => {
                for e in ft..ft + s.post_fault_ticks {
                    push(&mut out, f, e);
                }
                for e in ft.saturating_sub(s.pre_fault_ticks)..ft {
                    push(&mut out, f, e);
                }
                if ft > first {
                    for _ in 0..s.healthy_per_failure_flight {
                        push(&mut out, f, rng.gen_range(first..ft));
                    }
                }
            }
            None if m.ticks > first => {
                for _ in 0..s.healthy_per_healthy_flight {
                    push(&mut out, f, rng.gen_range(first..m.ticks));
                }
            }
            None => {}
        }
    }
    out
}

/// The windows `refs` as one time-major batch `[T][B][width]`: the first
/// `width` features of each row (a v1 model reads the v1 part of a
/// v1+motor_commands dataset).
pub fn batch(ds: &Dataset, refs: &[WindowRef], steps: usize, width: usize, out: &mut Vec<f32>) {
    let stride = ds.header.width;
    let w = width.min(stride);
    let b = refs.len();
    out.clear();
    out.resize(steps * b * w, 0.0);
    for (j, r) in refs.iter().enumerate() {
        let f = &ds.features[r.flight as usize];
        let start = r.end as usize + 1 - steps;
        for t in 0..steps {
            let src = (start + t) * stride;
            let dst = (t * b + j) * w;
            out[dst..dst + w].copy_from_slice(&f[src..src + w]);
        }
    }
}

/// Every window of flight `f` ending at `ends`, time-major `[T][B][width]`.
pub fn flight_windows(
    ds: &Dataset,
    f: usize,
    ends: &[usize],
    steps: usize,
    width: usize,
    out: &mut Vec<f32>,
) {
    let refs: Vec<WindowRef> = ends
        .iter()
        .map(|&e| WindowRef {
            flight: f as u32,
            end: e as u32,
            label: 0,
        })
        .collect();
    batch(ds, &refs, steps, width, out);
}
