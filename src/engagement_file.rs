//! The engagement record's file (`resume.file`): written before the first
//! motor command of each engagement and a few times a second while the
//! daemon flies a lost motor, removed when it hands the motors back for
//! good; read at start, so that a daemon that died while engaged (killed,
//! crashed, stopped by the watchdog) and was restarted flies on
//! (`propguard_core::resume`).
//!
//! Written atomically: a temporary file beside it, flushed to its device
//! and renamed over it, so a death in mid-write leaves the previous record
//! or the new one, never half of one. A file that cannot be used (not a
//! record, another airframe's or autopilot's, too old, written in the
//! future) is refused with its reason and removed; it never stops the
//! daemon from starting.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Duration;

use propguard_core::resume::{Engagement, SavedEngagement, SavedEngagementError};

use crate::autopilot::{Autopilot, MotorCurve};

/// Where the engagement record lives, and what it must belong to.
#[derive(Debug, Clone, PartialEq)]
pub struct EngagementFile {
    /// The file.
    pub path: PathBuf,
    /// The airframe flown.
    pub airframe: String,
    /// The autopilot's MAVLink system and component id.
    pub autopilot_ids: [u8; 2],
    /// Oldest record used (wall time since its last write).
    pub max_age: Duration,
}

/// A record this daemon may fly on: the engagement, and what the process
/// before knew of the autopilot.
#[derive(Debug, Clone, PartialEq)]
pub struct Resumable {
    /// What it flew.
    pub engagement: Engagement,
    /// The autopilot, if it knew.
    pub autopilot: Option<Autopilot>,
    /// ArduPilot's motor curve, if it had read it.
    pub motor_curve: Option<MotorCurve>,
    /// Wall time since the record was written (ms).
    pub age_ms: u64,
}

/// Why a record was not used.
#[derive(Debug, thiserror::Error)]
pub enum EngagementFileError {
    /// It could not be read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// It is not a usable record.
    #[error("{}: {source}", path.display())]
    Record {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        source: SavedEngagementError,
    },
    /// Written too long ago.
    #[error("{}: written {age_ms} ms ago (resume.max_age_ms = {max_ms}): stale", path.display())]
    Stale {
        /// The file.
        path: PathBuf,
        /// Its age (ms).
        age_ms: u64,
        /// The limit (ms).
        max_ms: u64,
    },
    /// Written with a clock ahead of this one.
    #[error("{}: written {ahead_ms} ms in the future", path.display())]
    Future {
        /// The file.
        path: PathBuf,
        /// How far ahead (ms).
        ahead_ms: u64,
    },
    /// Its autopilot or motor curve is not one this daemon can use.
    #[error("{}: {reason}", path.display())]
    Unusable {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// Another vehicle's or autopilot's.
    #[error("{}: {what} is {found}, this daemon's is {expected}", path.display())]
    Foreign {
        /// The file.
        path: PathBuf,
        /// Which field.
        what: &'static str,
        /// In the file.
        found: String,
        /// Configured.
        expected: String,
    },
}

/// Slack for a record written a little "ahead" (wall clocks of one machine
/// step; NTP slews), before it counts as written in the future.
const FUTURE_SLACK_MS: u64 = 1000;

impl EngagementFile {
    /// The record, if there is one this daemon may fly on, at wall time
    /// `now_unix_ms`; `Ok(None)` when there is none.
    pub fn load(&self, now_unix_ms: u64) -> Result<Option<Resumable>, EngagementFileError> {
        let path = || self.path.clone();
        let text = match std::fs::read_to_string(&self.path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(source) => return Err(EngagementFileError::Io { path: path(), source }),
        };
        let saved = SavedEngagement::parse(&text)
            .map_err(|source| EngagementFileError::Record { path: path(), source })?;
        if saved.airframe != self.airframe {
            return Err(EngagementFileError::Foreign {
                path: path(),
                what: "airframe",
                found: saved.airframe,
                expected: self.airframe.clone(),
            });
        }
        if saved.autopilot_ids != self.autopilot_ids {
            return Err(EngagementFileError::Foreign {
                path: path(),
                what: "autopilot (system, component)",
                found: format!("{:?}", saved.autopilot_ids),
                expected: format!("{:?}", self.autopilot_ids),
            });
        }
        if saved.written_unix_ms > now_unix_ms + FUTURE_SLACK_MS {
            return Err(EngagementFileError::Future {
                path: path(),
                ahead_ms: saved.written_unix_ms - now_unix_ms,
            });
        }
        let age_ms = now_unix_ms.saturating_sub(saved.written_unix_ms);
        let max_ms = self.max_age.as_millis() as u64;
        if age_ms > max_ms {
            return Err(EngagementFileError::Stale {
                path: path(),
                age_ms,
                max_ms,
            });
        }
        let unusable = |reason: String| EngagementFileError::Unusable { path: path(), reason };
        let autopilot = match saved.autopilot.as_deref() {
            None => None,
            Some(name) => {
                crate::config::parse_autopilot(name).map_err(|e| unusable(format!("autopilot {e}")))?
            }
        };
        let motor_curve = saved
            .motor_curve
            .map(MotorCurve::from_array)
            .transpose()
            .map_err(|e| unusable(e.to_string()))?;
        let engagement = saved
            .engagement()
            .map_err(|source| EngagementFileError::Record { path: path(), source })?;
        Ok(Some(Resumable {
            engagement,
            autopilot,
            motor_curve,
            age_ms,
        }))
    }

    /// Record `engagement`, with what is known of the autopilot, at wall
    /// time `now_unix_ms`.
    pub fn save(
        &self,
        engagement: &Engagement,
        autopilot: Option<Autopilot>,
        motor_curve: Option<MotorCurve>,
        now_unix_ms: u64,
    ) -> std::io::Result<()> {
        let mut saved = SavedEngagement::new(engagement, &self.airframe, self.autopilot_ids, now_unix_ms);
        saved.autopilot = autopilot.map(|a| a.name().to_string());
        saved.motor_curve = motor_curve.map(MotorCurve::to_array);
        self.write(&saved)
    }

    /// Write `saved` (a temporary file beside it, flushed, renamed over it).
    fn write(&self, saved: &SavedEngagement) -> std::io::Result<()> {
        let tmp = temporary(&self.path);
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(saved.to_json().as_bytes())?;
        f.write_all(b"\n")?;
        f.sync_data()?;
        std::fs::rename(&tmp, &self.path)
    }

    /// Remove the record (none there is fine).
    pub fn clear(&self) -> std::io::Result<()> {
        match std::fs::remove_file(&self.path) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(e),
            _ => Ok(()),
        }
    }
}

/// Wall time now (ms since the Unix epoch; 0 on a clock before it).
pub fn unix_ms_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

fn temporary(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".tmp");
    path.with_file_name(name)
}

#[cfg(test)]
mod tests {
    use propguard_core::detect::VehicleTime;
    use propguard_core::motors::{Motor, MotorHealth};
    use propguard_core::resume::Engagement;

    use super::*;

    const NOW_MS: u64 = 1_798_000_000_000;

    fn file(dir: &Path) -> EngagementFile {
        EngagementFile {
            path: dir.join("engagement.json"),
            airframe: "paper".into(),
            autopilot_ids: [1, 1],
            max_age: Duration::from_secs(5),
        }
    }

    fn engagement() -> Engagement {
        Engagement {
            health: MotorHealth::ALL_WORKING.with_failed(Motor::M3),
            first_failed: Motor::M3,
            target_ned_m: [0.0, 0.0, -5.0],
            target_since: VehicleTime::from_secs_f64(15.0),
            t: VehicleTime::from_secs_f64(16.0),
            rate_body_rad_s: [0.0, 0.0, 9.0],
            position_ned_m: [0.0, 0.0, -5.0],
        }
    }

    fn saved(written_unix_ms: u64) -> SavedEngagement {
        SavedEngagement::new(&engagement(), "paper", [1, 1], written_unix_ms)
    }

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("propguard-engagement-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn a_saved_record_loads_back_until_it_is_cleared() {
        let d = dir("roundtrip");
        let f = file(&d);
        assert!(f.load(NOW_MS).unwrap().is_none(), "no file: no record");
        let curve = MotorCurve::from_array([1100.0, 1900.0, 0.15, 0.95, 0.65]).unwrap();
        f.save(
            &engagement(),
            Some(Autopilot::ArduPilot),
            Some(curve),
            NOW_MS - 200,
        )
        .unwrap();
        let back = Resumable {
            engagement: engagement(),
            autopilot: Some(Autopilot::ArduPilot),
            motor_curve: Some(curve),
            age_ms: 200,
        };
        assert_eq!(f.load(NOW_MS).unwrap(), Some(back));
        assert!(!temporary(&f.path).exists(), "the temporary file was renamed");
        f.write(&SavedEngagement {
            autopilot: Some("betaflight".into()),
            ..saved(NOW_MS)
        })
        .unwrap();
        assert!(matches!(
            f.load(NOW_MS),
            Err(EngagementFileError::Unusable { .. })
        ));
        f.clear().unwrap();
        f.clear().unwrap();
        assert!(f.load(NOW_MS).unwrap().is_none());
        let _ = std::fs::remove_dir_all(d);
    }

    #[test]
    fn a_corrupted_stale_or_foreign_record_is_refused_with_its_reason() {
        let d = dir("refused");
        let f = file(&d);
        std::fs::write(&f.path, "{\"format\": \"propguard-engagement-v1\", \"health").unwrap();
        assert!(matches!(f.load(NOW_MS), Err(EngagementFileError::Record { .. })));
        std::fs::write(&f.path, [0xff, 0xfe, 0x00]).unwrap();
        assert!(matches!(
            f.load(NOW_MS),
            Err(EngagementFileError::Io { .. } | EngagementFileError::Record { .. })
        ));
        f.write(&saved(NOW_MS - 6000)).unwrap();
        let e = f.load(NOW_MS).unwrap_err();
        assert!(
            matches!(e, EngagementFileError::Stale { age_ms: 6000, .. }),
            "{e}"
        );
        f.write(&saved(NOW_MS + 60_000)).unwrap();
        assert!(matches!(f.load(NOW_MS), Err(EngagementFileError::Future { .. })));
        f.write(&SavedEngagement {
            autopilot_ids: [2, 1],
            ..saved(NOW_MS)
        })
        .unwrap();
        let e = f.load(NOW_MS).unwrap_err();
        assert!(e.to_string().contains("autopilot"), "{e}");
        f.write(&SavedEngagement {
            airframe: "mueller2014".into(),
            ..saved(NOW_MS)
        })
        .unwrap();
        assert!(matches!(
            f.load(NOW_MS),
            Err(EngagementFileError::Foreign { what: "airframe", .. })
        ));
        let _ = std::fs::remove_dir_all(d);
    }
}
