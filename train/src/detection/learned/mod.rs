//! The LSTM detectors: dataset, training, debounce calibration and scoring
//! (issue 5).
//!
//! - `detector dataset`: flights ([`Scenario::fly`]) recorded as feature rows
//!   (always `v1+motor_commands`; a `v1` model reads the first 18 columns).
//! - `detector train`: the paper's classifiers (4→3: LSTM 96 → LSTM 64 →
//!   linear 5 over 100 ticks; 3→2: LSTM 96 → LSTM 32 → linear 2 over 200),
//!   trained with Adam on windows drawn around and after the faults plus
//!   healthy windows ([`dataset::sample_windows`]); flights are split into
//!   training and validation by index (every `k`-th flight validates).
//!   `--init MODEL --hard-negatives N` fine-tunes a trained model with the N
//!   healthy training windows it scores most like a fault added
//!   ([`mine_hard_negatives`]): random healthy windows seldom land on the
//!   rare stretches of healthy flight that false-alarm. After
//!   training, the debounce is chosen on the validation flights for zero
//!   false alarms: every validation tick is evaluated (a full window each
//!   tick, as in flight), the largest healthy log-odds held `k` ticks plus
//!   `--margin` is the threshold for `k`, and `k` is the one whose threshold
//!   holds out of sample (each half of the flights' threshold replayed on
//!   the other half), then with the fewest misses and wrong motors, then the
//!   lowest median + p95 latency ([`super::campaign::choose`]). Because the
//!   healthy log-odds have a heavy tail, each threshold is first raised to
//!   the level that a tail fitted to the flights' maxima
//!   ([`super::tail::Tail`]) puts at one exceedance per 100 flight-hours
//!   (`--tail-rate-per-h`, 0 for the in-sample maximum alone). Threshold and
//!   ticks go into the model's metadata; the daemon and `eval detection
//!   --detector lstm` use them. The calibration report (`--report`, and
//!   `calibration.json` of a training run) lists every flight's healthy
//!   maxima and time, so the tail can be refitted without scoring again.
//! - Scoring replays the same [`Debouncer`] over the per-tick evidence, so it
//!   equals the online [`propguard_core::detect::WindowDetector`] (a test
//!   checks both on one flight). A false alarm is counted once per episode:
//!   after one the detector is reset and stays mute until its score drops
//!   below the threshold (a real flight would have been taken over at its
//!   first tick).
//!
//! Split by concern (issue 26): `scoring` turns a flight into per-tick
//! evidence and replays the debounce over it, `calibration` chooses the
//! debounce and runs `detector calibrate`, `train` runs `detector train`
//! (its learning curve in `curve`), and `recording` flies and records
//! `detector dataset`. Everything public is re-exported here, so callers
//! keep naming `learned::…`.
//!
//! [`Scenario::fly`]: super::flights::Scenario::fly
//! [`dataset::sample_windows`]: super::dataset::sample_windows
//! [`Debouncer`]: propguard_core::detect::Debouncer

mod calibration;
mod curve;
mod recording;
mod scoring;
mod train;

pub use calibration::{calibrate, run_calibrate, trace, CalibrateArgs};
pub use curve::CurvePoint;
pub use recording::{default_scenario, run_dataset, DatasetArgs, ShapingArg};
pub use scoring::{flight_evidence, mine_hard_negatives, score, score_all};
pub use train::{defaults, run_train, TrainArgs};
