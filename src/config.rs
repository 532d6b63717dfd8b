//! The daemon's typed configuration: a TOML file (every key optional, with
//! the defaults below) overlaid by command-line flags, validated once at
//! start-up. Every error names the field (`link.connect`, `models.dir`, …)
//! so that a bad value is refused before any MAVLink traffic.

use std::path::{Path, PathBuf};

use propguard_core::detector::{ResidualSettings, SHIPPED_IDENTIFY};
use propguard_core::shown_target::TargetShaping;
use propguard_core::supervisor::SupervisorParams;
use propguard_core::Airframe;
use serde::{Deserialize, Serialize};

use crate::link::{Endpoint, SigningKey};

pub use propguard_core::supervisor::{AfterFault, Controller, EngageMode};

/// `[link] autopilot`: `"auto"` (from its HEARTBEAT: MAV_AUTOPILOT_PX4 or
/// GENERIC is px4, ARDUPILOTMEGA ardupilot), `"px4"` (and PropGuard's SITL:
/// ACTUATOR_OUTPUT_STATUS, SET_ACTUATOR_CONTROL_TARGET) or `"ardupilot"`
/// (SERVO_OUTPUT_RAW, its motor parameters, the Lua bridge); `None` is auto.
mod autopilot_setting {
    use serde::{Deserialize, Deserializer, Serializer};

    use crate::autopilot::Autopilot;

    /// The names a config or flag may give.
    pub const NAMES: [&str; 3] = ["auto", "px4", "ardupilot"];

    /// `name` as a setting (`None`: auto), or why not.
    pub fn parse(name: &str) -> Result<Option<Autopilot>, String> {
        match name {
            "auto" => Ok(None),
            "px4" => Ok(Some(Autopilot::Px4)),
            "ardupilot" => Ok(Some(Autopilot::ArduPilot)),
            other => Err(format!("unknown variant `{other}`, expected one of {NAMES:?}")),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Autopilot>, D::Error> {
        let name = String::deserialize(d)?;
        parse(&name).map_err(serde::de::Error::custom)
    }

    pub fn serialize<S: Serializer>(v: &Option<Autopilot>, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(v.map_or("auto", Autopilot::name))
    }
}

pub use autopilot_setting::{parse as parse_autopilot, NAMES as AUTOPILOT_NAMES};

/// Which fault detector the supervisor listens to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum DetectorKind {
    /// The physics residual on motor commands and gyro (default; no model file).
    Residual,
    /// The LSTM detectors `models.dir/detector_4to3.onnx` (and `detector_3to2.onnx`).
    Lstm,
    /// Both, fused: agreement confirms at lower thresholds, the residual alone at its own.
    Fused,
}

/// How the daemon reaches PX4's motors (`px4.bridge`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Px4BridgeKind {
    /// None: on PX4 the daemon detects and alerts only (PX4 ≥ 1.14 takes no
    /// motor override over MAVLink).
    #[default]
    None,
    /// PX4's uXRCE-DDS bridge: offboard mode with direct actuator control,
    /// published beside the Micro XRCE-DDS Agent (a build with the
    /// `px4-dds` feature; docs/px4.md).
    Dds,
}

/// `[px4]`: taking a PX4 over (docs/px4.md).
#[derive(Debug, Clone, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct Px4Config {
    /// How the motors are reached.
    pub bridge: Px4BridgeKind,
    /// The DDS domain (PX4's `UXRCE_DDS_DOM_ID`, 0 by default).
    pub dds_domain: u16,
}

/// Log output format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum LogFormat {
    /// One JSON object per line.
    Json,
    /// Human-readable.
    Pretty,
}

/// A configuration value that cannot be used: which field, and why.
#[derive(Debug, thiserror::Error)]
#[error("config `{field}`: {reason}")]
pub struct ConfigError {
    /// Dotted TOML path of the field (or `--flag`).
    pub field: String,
    /// What is wrong.
    pub reason: String,
}

impl ConfigError {
    /// An error of `field`.
    pub fn new(field: impl Into<String>, reason: impl Into<String>) -> ConfigError {
        ConfigError {
            field: field.into(),
            reason: reason.into(),
        }
    }
}

/// `[link]`.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinkConfig {
    /// Autopilot address, `udp:HOST:PORT` (the daemon sends to it first) or
    /// `serial:DEVICE:BAUD` (e.g. `serial:/dev/ttyS0:921600`).
    pub connect: String,
    /// MAVLink 2 signing key file (32 raw bytes or 64 hex digits, mode 0600):
    /// then every packet sent is signed and unsigned or wrongly signed packets
    /// are ignored (and counted).
    pub signing_key: Option<PathBuf>,
    /// Refuse to start without `signing_key` (deployments: an unsigned link
    /// lets anyone on it command the motors through the autopilot).
    pub require_signing: bool,
    /// Autopilot MAVLink system id accepted (1..=255).
    pub autopilot_system_id: u8,
    /// Autopilot component id accepted.
    pub autopilot_component_id: u8,
    /// Our system id (normally the autopilot's: a companion shares its vehicle's id).
    pub system_id: u8,
    /// Our component id (MAV_COMP_ID_ONBOARD_COMPUTER = 191).
    pub component_id: u8,
    /// Every receive waits at most this long (ms).
    pub recv_timeout_ms: u64,
    /// No telemetry for this long (wall ms) = link lost: stop overriding.
    pub link_timeout_ms: u64,
    /// No telemetry for this long (wall ms): send a HEARTBEAT so that an
    /// autopilot answering only its last peer (PX4 udp server mode, the SITL)
    /// streams to us again.
    pub reclaim_after_ms: u64,
    /// Telemetry rate requested with MAV_CMD_SET_MESSAGE_INTERVAL (Hz). The
    /// daemon ticks once per attitude sample, so every policy and LSTM
    /// detector it loads must have been trained at this rate (their `dt_s`).
    pub stream_hz: f64,
    /// Which autopilot: `auto` (from its HEARTBEAT), `px4` or `ardupilot`.
    #[serde(with = "autopilot_setting")]
    pub autopilot: Option<crate::autopilot::Autopilot>,
    /// PX4's reported motor outputs (ACTUATOR_OUTPUT_STATUS in PWM): the PWM
    /// at zero thrust (PWM_MAIN_MIN, µs). Below it by 25 µs a motor is stopped.
    pub pwm_min_us: f64,
    /// The PWM at full thrust (PWM_MAIN_MAX, µs).
    pub pwm_max_us: f64,
    /// Inbound datagrams decoded per second at most (UDP; 0 = no limit). The
    /// daemon needs about 400 at 100 Hz streams; the rest of a flood is dropped
    /// undecoded and counted. Raise it for a SITL faster than real time.
    pub max_inbound_per_s: u32,
}

impl Default for LinkConfig {
    fn default() -> Self {
        LinkConfig {
            connect: "udp:127.0.0.1:14540".into(),
            signing_key: None,
            require_signing: false,
            autopilot_system_id: 1,
            autopilot_component_id: 1,
            system_id: 1,
            component_id: 191,
            recv_timeout_ms: 20,
            link_timeout_ms: 500,
            reclaim_after_ms: 15,
            stream_hz: 100.0,
            max_inbound_per_s: 5000,
            autopilot: None,
            pwm_min_us: 1000.0,
            pwm_max_us: 2000.0,
        }
    }
}

/// `[models]`.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelsConfig {
    /// Folder with `policy_4.onnx`, `policy_3.onnx`, `policy_2.onnx`.
    pub dir: PathBuf,
    /// Overrides of the file names (relative to `dir` or absolute).
    pub policy_4: Option<PathBuf>,
    /// 3-motor policy file.
    pub policy_3: Option<PathBuf>,
    /// 2-motor policy file.
    pub policy_2: Option<PathBuf>,
    /// ONNX Runtime shared library (else `ORT_DYLIB_PATH`, else found beside the binary: `ort_runtime`).
    pub ort_lib: Option<PathBuf>,
}

impl Default for ModelsConfig {
    fn default() -> Self {
        ModelsConfig {
            dir: PathBuf::from("onnx"),
            policy_4: None,
            policy_3: None,
            policy_2: None,
            ort_lib: None,
        }
    }
}

impl ModelsConfig {
    /// The file of the `stage` (`4to3` | `3to2`) LSTM detector.
    pub fn detector_path(&self, stage: &str) -> PathBuf {
        self.dir.join(format!("detector_{stage}.onnx"))
    }

    /// The file of the `motors`-motor policy.
    pub fn policy_path(&self, motors: usize) -> PathBuf {
        let given = match motors {
            4 => self.policy_4.as_ref(),
            3 => self.policy_3.as_ref(),
            _ => self.policy_2.as_ref(),
        };
        match given {
            Some(p) if p.is_absolute() => p.clone(),
            Some(p) => self.dir.join(p),
            None => self.dir.join(format!("policy_{motors}.onnx")),
        }
    }
}

/// `[supervisor]`.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct SupervisorConfig {
    /// When to take the motors.
    pub engage: EngageMode,
    /// What to fly towards after a fault.
    pub after_fault: AfterFault,
    /// What flies three and two motors: `ppo` (the policies) or
    /// `model-based` (the classic controller, `propguard_core::model_based`).
    pub controller: Controller,
    /// A state older than this (vehicle ms) is stale and never used.
    pub stale_after_ms: u64,
    /// `always` mode takes over above this height (m).
    pub always_engage_height_m: f64,
    /// Landing descent speed (m/s).
    pub land_speed_m_s: f64,
    /// The fault detector.
    pub detector: DetectorKind,
    /// Fusion: residual score at or above which it agrees with the LSTM.
    /// The three fusion values belong to the 4→3 LSTM model: one that
    /// records its rule (`fusion_*` metadata) is flown with it; a value set
    /// here overrides it, with a warning; with neither, the built-in rule
    /// ([`BUILT_IN_FUSION`]) is flown, with a warning.
    pub fused_residual_agree: Option<f64>,
    /// Fusion: LSTM log-odds at or above which it agrees with the residual.
    pub fused_lstm_agree: Option<f64>,
    /// Fusion: consecutive ticks of agreement on one motor that confirm it
    /// (a one-tick agreement false-alarmed in the healthy evaluation hours).
    pub fused_agree_ticks: Option<u32>,
    /// Residual detector threshold (twice the log-likelihood ratio).
    pub residual_threshold: f64,
    /// Evaluations the threshold must hold to confirm a fault.
    pub residual_ticks: u32,
    /// Gyro noise assumed by the residual model (rad/s).
    pub gyro_noise_rad_s: f64,
    /// Latency compensation (vehicle ms): a command computed from the state at
    /// `t` reaches the motors one control period later, so the policy is shown
    /// the state predicted this far ahead. 0 disables it.
    pub predict_ms: u64,
    /// The six target-shaping gains below belong to a policy: each policy
    /// file records the values it was evaluated with (`shaping_*` metadata),
    /// and the daemon flies those. A value set here overrides the model's,
    /// with a warning; unset, and with no model recording one, the built-in
    /// default (`TargetShaping::DEFAULT`) is flown.
    ///
    /// Integral gain of the vertical target trim of a policy flight (1/s; 0
    /// turns it off): the policy is shown a target shifted by the integral
    /// of its height error, which takes out a policy's steady sag
    /// (`propguard_core::target_trim`).
    pub trim_gain_per_s: Option<f64>,
    /// Integral gain of the horizontal target trim (1/s; 0 turns it off),
    /// with three or four working motors only: the two-motor policy's
    /// horizontal error is an orbit, which an integral makes worse.
    pub horizontal_trim_gain_per_s: Option<f64>,
    /// Integral gain of the horizontal target trim with two working motors
    /// (1/s; 0 turns it off), on top of the outer loop below.
    pub two_motor_horizontal_trim_gain_per_s: Option<f64>,
    /// Speed limit of the target a policy is shown once a motor is lost
    /// (m/s; 0 turns it off): a jump of the target (`after_fault = follow`)
    /// becomes a ramp (`propguard_core::target_ramp`). A healthy vehicle
    /// (`engage = always`) follows its autopilot's setpoints unramped.
    pub target_speed_m_s: Option<f64>,
    /// Gain on a small horizontal error shown to the two-motor policy (1
    /// turns it off; `propguard_core::target_boost`): its own hold is loose.
    pub two_motor_error_gain: Option<f64>,
    /// Velocity lead of the two-motor policy's target (s; 0 turns it off):
    /// the velocity times this is shown as an error against it.
    pub two_motor_velocity_lead_s: Option<f64>,
}

impl SupervisorConfig {
    /// What the decision core's supervisor is told, with the target shaping
    /// that `measured` (the policies' metadata) records, overridden by each
    /// gain set in the config ([`SupervisorConfig::target_shaping`]).
    pub fn params(&self, measured: Option<&TargetShaping>) -> SupervisorParams {
        SupervisorParams {
            engage: self.engage,
            after_fault: self.after_fault,
            stale_after_ms: self.stale_after_ms,
            always_engage_height_m: self.always_engage_height_m,
            land_speed_m_s: self.land_speed_m_s,
            predict_ms: self.predict_ms,
            shaping: self.target_shaping(measured).0,
            controller: self.controller,
        }
    }

    /// The six gains as set in the config (None: not set), in the order of
    /// `TargetShaping::METADATA_KEYS`, with their config names.
    pub fn shaping_overrides(&self) -> [(&'static str, Option<f64>); 6] {
        [
            ("supervisor.trim_gain_per_s", self.trim_gain_per_s),
            (
                "supervisor.horizontal_trim_gain_per_s",
                self.horizontal_trim_gain_per_s,
            ),
            (
                "supervisor.two_motor_horizontal_trim_gain_per_s",
                self.two_motor_horizontal_trim_gain_per_s,
            ),
            ("supervisor.target_speed_m_s", self.target_speed_m_s),
            ("supervisor.two_motor_error_gain", self.two_motor_error_gain),
            (
                "supervisor.two_motor_velocity_lead_s",
                self.two_motor_velocity_lead_s,
            ),
        ]
    }

    /// How a policy's target is shaped: `measured` (or the built-in default)
    /// with each gain set in the config instead, and the config names of the
    /// gains that differ from what the model was measured with.
    pub fn target_shaping(&self, measured: Option<&TargetShaping>) -> (TargetShaping, Vec<&'static str>) {
        let base = measured.copied().unwrap_or(TargetShaping::DEFAULT).values();
        let mut v = base;
        let mut overridden = Vec::new();
        for (i, (name, set)) in self.shaping_overrides().into_iter().enumerate() {
            if let Some(x) = set {
                if measured.is_some() && x != base[i] {
                    overridden.push(name);
                }
                v[i] = x;
            }
        }
        (TargetShaping::from_values(v), overridden)
    }
}

/// The agreement rule flown when neither the 4→3 model nor the config gives
/// one: chosen on seed-2001 calibration flights with an earlier 4→3 model
/// (docs/results.md, "Fused"), not re-measured with the committed one.
pub const BUILT_IN_FUSION: propguard_core::detect::agreement::AgreementRule =
    propguard_core::detect::agreement::AgreementRule {
        residual_agree: 12.0,
        lstm_agree: 3.0,
        ticks: propguard_core::detector::DEFAULT_AGREE_TICKS,
    };

impl SupervisorConfig {
    /// The agreement rule of `fused`: `measured` (the 4→3 model's) or
    /// [`BUILT_IN_FUSION`], with each value set in the config instead, and
    /// the config names of those that differ from the model's.
    pub fn fusion_rule(
        &self,
        measured: Option<&propguard_core::detect::agreement::AgreementRule>,
    ) -> (
        propguard_core::detect::agreement::AgreementRule,
        Vec<&'static str>,
    ) {
        let base = measured.copied().unwrap_or(BUILT_IN_FUSION);
        let mut rule = base;
        let mut overridden = Vec::new();
        if let Some(v) = self.fused_residual_agree {
            if measured.is_some() && v != base.residual_agree {
                overridden.push("supervisor.fused_residual_agree");
            }
            rule.residual_agree = v;
        }
        if let Some(v) = self.fused_lstm_agree {
            if measured.is_some() && v != base.lstm_agree {
                overridden.push("supervisor.fused_lstm_agree");
            }
            rule.lstm_agree = v;
        }
        if let Some(v) = self.fused_agree_ticks {
            if measured.is_some() && v != base.ticks {
                overridden.push("supervisor.fused_agree_ticks");
            }
            rule.ticks = v;
        }
        (rule, overridden)
    }
}

impl Default for SupervisorConfig {
    fn default() -> Self {
        let p = SupervisorParams::default();
        SupervisorConfig {
            engage: p.engage,
            after_fault: p.after_fault,
            controller: p.controller,
            stale_after_ms: p.stale_after_ms,
            always_engage_height_m: p.always_engage_height_m,
            land_speed_m_s: p.land_speed_m_s,
            detector: DetectorKind::Residual,
            fused_residual_agree: None,
            fused_lstm_agree: None,
            fused_agree_ticks: None,
            residual_threshold: ResidualSettings::SHIPPED.threshold,
            residual_ticks: ResidualSettings::SHIPPED.ticks,
            gyro_noise_rad_s: ResidualSettings::SHIPPED.gyro_noise_rad_s,
            predict_ms: p.predict_ms,
            trim_gain_per_s: None,
            horizontal_trim_gain_per_s: None,
            two_motor_horizontal_trim_gain_per_s: None,
            target_speed_m_s: None,
            two_motor_error_gain: None,
            two_motor_velocity_lead_s: None,
        }
    }
}

/// `[identify]`: the residual model learnt in flight (`propguard_core::identification`).
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct IdentifyConfig {
    /// Identify the vehicle's residual model from its healthy flight.
    pub enabled: bool,
    /// Where the identified model is saved, and read at start (none: not kept).
    pub file: Option<PathBuf>,
    /// Solve after this much new airborne data (s).
    pub solve_every_s: f64,
    /// Stop after this much data in one run (s).
    pub until_s: f64,
}

impl Default for IdentifyConfig {
    fn default() -> Self {
        IdentifyConfig {
            enabled: true,
            file: None,
            solve_every_s: SHIPPED_IDENTIFY.solve_every_s,
            until_s: SHIPPED_IDENTIFY.until_s,
        }
    }
}

/// `[resume]`: the engagement record that lets a restarted daemon fly on
/// (`propguard_core::resume`).
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct ResumeConfig {
    /// Where each engagement is recorded, and read at start (none: a
    /// restarted daemon starts afresh). Best on tmpfs (`/run/propguard`,
    /// the unit's `RuntimeDirectory=`): it is written before the first
    /// command, so a slow disk would delay the takeover.
    pub file: Option<PathBuf>,
    /// A record last written longer ago than this (wall time) is stale.
    pub max_age_ms: u64,
}

impl Default for ResumeConfig {
    fn default() -> Self {
        ResumeConfig {
            file: None,
            max_age_ms: 5000,
        }
    }
}

/// `[log]`.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct LogConfig {
    /// Output format.
    pub format: LogFormat,
    /// Decision record, one JSON object per line.
    pub record: Option<PathBuf>,
}

impl Default for LogConfig {
    fn default() -> Self {
        LogConfig {
            format: LogFormat::Pretty,
            record: None,
        }
    }
}

/// The TOML file as written.
#[derive(Debug, Clone, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct FileConfig {
    /// Airframe preset or TOML file.
    pub airframe: Option<String>,
    /// `[link]`.
    pub link: LinkConfig,
    /// `[models]`.
    pub models: ModelsConfig,
    /// `[supervisor]`.
    pub supervisor: SupervisorConfig,
    /// `[identify]`.
    pub identify: IdentifyConfig,
    /// `[resume]`.
    pub resume: ResumeConfig,
    /// `[log]`.
    pub log: LogConfig,
    /// `[px4]`.
    pub px4: Px4Config,
}

/// Validated configuration.
#[derive(Debug, Clone)]
pub struct Config {
    /// The vehicle's physical parameters.
    pub airframe: Airframe,
    /// Autopilot address.
    pub connect: Endpoint,
    /// The signing secret read from `link.signing_key`.
    pub signing_key: Option<SigningKey>,
    /// `[link]`.
    pub link: LinkConfig,
    /// `[models]`.
    pub models: ModelsConfig,
    /// `[supervisor]`.
    pub supervisor: SupervisorConfig,
    /// `[identify]`.
    pub identify: IdentifyConfig,
    /// `[resume]`.
    pub resume: ResumeConfig,
    /// `[log]`.
    pub log: LogConfig,
    /// `[px4]`.
    pub px4: Px4Config,
}

impl Config {
    /// Configuration for an airframe preset or TOML file, every other value default.
    pub fn for_airframe(name_or_path: &str) -> Result<Config, ConfigError> {
        FileConfig {
            airframe: Some(name_or_path.into()),
            ..FileConfig::default()
        }
        .validate()
    }

    /// Parse and validate a TOML text.
    pub fn from_toml_str(text: &str) -> Result<Config, ConfigError> {
        FileConfig::parse(text)?.validate()
    }
}

impl FileConfig {
    /// Parse TOML (unknown keys are errors).
    pub fn parse(text: &str) -> Result<FileConfig, ConfigError> {
        toml::from_str(text).map_err(|e| {
            let field = e
                .span()
                .map(|s| format!("at byte {}", s.start))
                .unwrap_or_else(|| "file".into());
            // toml gives no message for `key =` with nothing after it.
            let reason = match e.message().trim() {
                "" => "TOML syntax error: a value is missing here".to_string(),
                m => m.to_string(),
            };
            ConfigError::new(field, reason)
        })
    }

    /// Read a TOML file.
    pub fn read(path: &Path) -> Result<FileConfig, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| ConfigError::new("--config", format!("{}: {e}", path.display())))?;
        FileConfig::parse(&text)
            .map_err(|e| ConfigError::new(e.field, format!("{}: {}", path.display(), e.reason)))
    }

    /// Check every value.
    pub fn validate(self) -> Result<Config, ConfigError> {
        let airframe_name = self.airframe.clone().unwrap_or_else(|| "paper".into());
        let airframe =
            Airframe::resolve(&airframe_name).map_err(|e| ConfigError::new("airframe", e.to_string()))?;
        let connect = Endpoint::parse(&self.link.connect)
            .map_err(|r| ConfigError::new("link.connect", r.to_string()))?;
        let signing_key = match &self.link.signing_key {
            Some(p) => {
                Some(SigningKey::read(p).map_err(|e| ConfigError::new("link.signing_key", e.to_string()))?)
            }
            None if self.link.require_signing => {
                return Err(ConfigError::new(
                    "link.signing_key",
                    "required (link.require_signing = true): a key file of 32 raw bytes or 64 hex digits, mode 0600",
                ))
            }
            None => None,
        };
        let l = &self.link;
        if l.autopilot_system_id == 0 {
            return Err(ConfigError::new("link.autopilot_system_id", "must be 1..=255"));
        }
        if l.system_id == 0 {
            return Err(ConfigError::new("link.system_id", "must be 1..=255"));
        }
        for (field, v, lo, hi) in [
            ("link.recv_timeout_ms", l.recv_timeout_ms, 1, 1000),
            ("link.link_timeout_ms", l.link_timeout_ms, 10, 60_000),
            ("link.reclaim_after_ms", l.reclaim_after_ms, 1, 10_000),
            (
                "supervisor.stale_after_ms",
                self.supervisor.stale_after_ms,
                10,
                1000,
            ),
            ("supervisor.predict_ms", self.supervisor.predict_ms, 0, 100),
        ] {
            if !(lo..=hi).contains(&v) {
                return Err(ConfigError::new(field, format!("{v} is outside {lo}..={hi}")));
            }
        }
        if !(l.stream_hz.is_finite() && (10.0..=400.0).contains(&l.stream_hz)) {
            return Err(ConfigError::new("link.stream_hz", "must be 10..=400 Hz"));
        }
        if !(l.pwm_min_us.is_finite() && (500.0..=1500.0).contains(&l.pwm_min_us)) {
            return Err(ConfigError::new(
                "link.pwm_min_us",
                format!("{} is outside 500..=1500", l.pwm_min_us),
            ));
        }
        if !(l.pwm_max_us.is_finite() && l.pwm_max_us >= l.pwm_min_us + 100.0 && l.pwm_max_us <= 2500.0) {
            return Err(ConfigError::new(
                "link.pwm_max_us",
                format!(
                    "{} must be 100 µs above pwm_min_us and at most 2500",
                    l.pwm_max_us
                ),
            ));
        }
        if self.px4.bridge == Px4BridgeKind::Dds {
            if !cfg!(feature = "px4-dds") {
                return Err(ConfigError::new(
                    "px4.bridge",
                    "this propguard was built without the DDS bridge: build it with \
                     `cargo build --release --features px4-dds`",
                ));
            }
            if l.autopilot == Some(crate::autopilot::Autopilot::ArduPilot) {
                return Err(ConfigError::new(
                    "px4.bridge",
                    "dds takes over a PX4, and link.autopilot = ardupilot",
                ));
            }
            // RTPS maps a domain onto UDP ports 7400 + 250·domain: 232 is the last that fits.
            if self.px4.dds_domain > 232 {
                return Err(ConfigError::new(
                    "px4.dds_domain",
                    format!("{} is outside 0..=232", self.px4.dds_domain),
                ));
            }
        }
        let s = &self.supervisor;
        for (field, v, lo, hi) in [
            (
                "supervisor.always_engage_height_m",
                s.always_engage_height_m,
                0.1,
                100.0,
            ),
            ("supervisor.land_speed_m_s", s.land_speed_m_s, 0.05, 3.0),
            ("supervisor.residual_threshold", s.residual_threshold, 1.0, 1e6),
            ("supervisor.gyro_noise_rad_s", s.gyro_noise_rad_s, 1e-4, 1.0),
            (
                "identify.solve_every_s",
                self.identify.solve_every_s,
                10.0,
                3600.0,
            ),
            ("identify.until_s", self.identify.until_s, 10.0, 86_400.0),
        ] {
            if !(v.is_finite() && (lo..=hi).contains(&v)) {
                return Err(ConfigError::new(field, format!("{v} is outside {lo}..={hi}")));
            }
        }
        for ((field, set), (lo, hi)) in s.shaping_overrides().into_iter().zip([
            (0.0, 2.0),
            (0.0, 2.0),
            (0.0, 2.0),
            (0.0, 10.0),
            (1.0, 4.0),
            (0.0, 2.0),
        ]) {
            if let Some(v) = set.filter(|v| !(v.is_finite() && (lo..=hi).contains(v))) {
                return Err(ConfigError::new(field, format!("{v} is outside {lo}..={hi}")));
            }
        }
        if !(1..=100).contains(&s.residual_ticks) {
            return Err(ConfigError::new("supervisor.residual_ticks", "must be 1..=100"));
        }
        if s.fused_agree_ticks.is_some_and(|t| !(1..=100).contains(&t)) {
            return Err(ConfigError::new(
                "supervisor.fused_agree_ticks",
                "must be 1..=100",
            ));
        }
        for (field, set, lo, hi) in [
            (
                "supervisor.fused_residual_agree",
                s.fused_residual_agree,
                1.0,
                1e6,
            ),
            ("supervisor.fused_lstm_agree", s.fused_lstm_agree, -20.0, 100.0),
        ] {
            if let Some(v) = set.filter(|v| !(v.is_finite() && (lo..=hi).contains(v))) {
                return Err(ConfigError::new(field, format!("{v} is outside {lo}..={hi}")));
            }
        }
        if !self.models.dir.is_dir() {
            return Err(ConfigError::new(
                "models.dir",
                format!("{} is not a folder", self.models.dir.display()),
            ));
        }
        // `lstm` flies both LSTMs; `fused` leaves 3→2 to the residual detector.
        let stages: &[&str] = match s.detector {
            DetectorKind::Residual => &[],
            DetectorKind::Fused => &["4to3"],
            DetectorKind::Lstm => &["4to3", "3to2"],
        };
        if let Some(missing) = stages
            .iter()
            .map(|st| self.models.detector_path(st))
            .find(|p| !p.is_file())
        {
            return Err(ConfigError::new(
                "supervisor.detector",
                format!(
                    "{:?} needs {} (train it with `propguard-train detector train`)",
                    s.detector,
                    missing.display()
                ),
            ));
        }
        for (field, file) in [
            ("identify.file", &self.identify.file),
            ("resume.file", &self.resume.file),
        ] {
            let Some(f) = file else { continue };
            let parent = f
                .parent()
                .filter(|p| !p.as_os_str().is_empty())
                .unwrap_or(Path::new("."));
            if !parent.is_dir() || f.is_dir() {
                return Err(ConfigError::new(
                    field,
                    format!("{}: not a file in an existing folder", f.display()),
                ));
            }
        }
        if !(100..=60_000).contains(&self.resume.max_age_ms) {
            return Err(ConfigError::new("resume.max_age_ms", "must be 100..=60000"));
        }
        Ok(Config {
            airframe,
            connect,
            signing_key,
            link: self.link,
            models: self.models,
            supervisor: self.supervisor,
            identify: self.identify,
            resume: self.resume,
            log: self.log,
            px4: self.px4,
        })
    }
}

/// Every key of the config file as a dotted path (`airframe`,
/// `link.connect`, …), sorted: [`FileConfig::default`] serialized and its
/// tables walked, so that a list of fields (the fuzzing's, a tool's)
/// follows the types instead of drifting from them. Through JSON, not
/// TOML, because TOML drops the `None` of optional keys (`link.signing_key`).
pub fn known_fields() -> Vec<String> {
    fn walk(prefix: &str, value: &serde_json::Value, out: &mut Vec<String>) {
        let serde_json::Value::Object(table) = value else {
            out.push(prefix.to_string());
            return;
        };
        for (key, value) in table {
            let path = match prefix {
                "" => key.clone(),
                p => format!("{p}.{key}"),
            };
            walk(&path, value, out);
        }
    }
    let defaults = serde_json::to_value(FileConfig::default()).expect("the defaults serialize");
    let mut out = Vec::new();
    walk("", &defaults, &mut out);
    out.sort();
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate() {
        let c = Config::from_toml_str("[models]\ndir = \"src\"\n").unwrap();
        assert_eq!(c.connect, Endpoint::Udp(([127, 0, 0, 1], 14540).into()));
        assert!(c.signing_key.is_none());
        assert_eq!(c.supervisor.engage, EngageMode::OnFault);
        assert_eq!(c.models.policy_path(3), PathBuf::from("src/policy_3.onnx"));
    }

    #[test]
    fn errors_name_the_field() {
        let cases = [
            (
                "[link]\nconnect = \"tcp:1.2.3.4:5\"\n[models]\ndir=\"src\"",
                "link.connect",
            ),
            ("[link]\nstream_hz = 1.0\n[models]\ndir=\"src\"", "link.stream_hz"),
            (
                "[link]\nrequire_signing = true\n[models]\ndir=\"src\"",
                "link.signing_key",
            ),
            (
                "[supervisor]\nland_speed_m_s = -1.0\n[models]\ndir=\"src\"",
                "supervisor.land_speed_m_s",
            ),
            (
                "[supervisor]\ntwo_motor_error_gain = 0.5\n[models]\ndir=\"src\"",
                "supervisor.two_motor_error_gain",
            ),
            ("[models]\ndir = \"/nonexistent\"", "models.dir"),
            (
                "[supervisor]\ndetector = \"lstm\"\n[models]\ndir = \"src\"",
                "supervisor.detector",
            ),
            ("airframe = \"nope\"\n[models]\ndir=\"src\"", "airframe"),
        ];
        for (text, field) in cases {
            let e = Config::from_toml_str(text).unwrap_err();
            assert_eq!(e.field, field, "{text}: {e}");
        }
        let e = Config::from_toml_str("[link]\nbogus = 1").unwrap_err();
        assert!(e.reason.contains("bogus"), "{e}");
    }

    #[test]
    fn lstm_needs_both_detectors_and_fused_only_the_first() {
        let dir = std::env::temp_dir().join(format!("propguard-config-lstm-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("detector_4to3.onnx"), b"").unwrap();
        let text = |detector: &str| {
            format!(
                "[supervisor]\ndetector = \"{detector}\"\n[models]\ndir = {:?}",
                dir.display().to_string()
            )
        };
        let e = Config::from_toml_str(&text("lstm")).unwrap_err();
        assert_eq!(e.field, "supervisor.detector", "{e}");
        assert!(e.reason.contains("detector_3to2.onnx"), "{e}");
        Config::from_toml_str(&text("fused")).unwrap();
        std::fs::write(dir.join("detector_3to2.onnx"), b"").unwrap();
        Config::from_toml_str(&text("lstm")).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_example_config_parses() {
        let text =
            std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/systemd/propguard.toml")).unwrap();
        let f = FileConfig::parse(&text).unwrap();
        assert_eq!(f.models.dir, PathBuf::from("/usr/share/propguard/onnx"));
        assert_eq!(f.supervisor.predict_ms, 10);
        // The example sets no shaping gain: the policies' own are flown.
        assert!(f.supervisor.shaping_overrides().iter().all(|(_, v)| v.is_none()));
        let measured = TargetShaping::NONE;
        assert_eq!(f.supervisor.target_shaping(Some(&measured)), (measured, vec![]));
    }

    #[test]
    fn a_shaping_gain_in_the_config_overrides_the_models_and_is_named() {
        let c = Config::from_toml_str("[supervisor]\ntrim_gain_per_s = 0.5\n[models]\ndir=\"src\"").unwrap();
        let measured = TargetShaping::DEFAULT;
        let (shaping, overridden) = c.supervisor.target_shaping(Some(&measured));
        assert_eq!(shaping.vertical_trim_gain_per_s, 0.5);
        assert_eq!(
            shaping.horizontal_trim_gain_per_s,
            measured.horizontal_trim_gain_per_s
        );
        assert_eq!(overridden, vec!["supervisor.trim_gain_per_s"]);
        let e = Config::from_toml_str("[supervisor]\ntwo_motor_error_gain = 0.5\n[models]\ndir=\"src\"")
            .unwrap_err();
        assert_eq!(e.field, "supervisor.two_motor_error_gain");
    }

    #[test]
    fn the_fusion_rule_is_the_models_unless_the_config_sets_a_value() {
        use propguard_core::detect::agreement::AgreementRule;
        let c = Config::from_toml_str("[supervisor]\nfused_agree_ticks = 3\n[models]\ndir=\"src\"").unwrap();
        let measured = AgreementRule {
            residual_agree: 20.0,
            lstm_agree: 4.0,
            ticks: 2,
        };
        let (rule, overridden) = c.supervisor.fusion_rule(Some(&measured));
        assert_eq!((rule.residual_agree, rule.lstm_agree, rule.ticks), (20.0, 4.0, 3));
        assert_eq!(overridden, vec!["supervisor.fused_agree_ticks"]);
        let (rule, overridden) = SupervisorConfig::default().fusion_rule(None);
        assert_eq!((rule, overridden), (BUILT_IN_FUSION, vec![]));
    }

    #[test]
    fn engage_and_after_fault_parse() {
        let c = Config::from_toml_str(
            "[supervisor]\nengage = \"always\"\nafter_fault = \"land\"\n[models]\ndir=\"src\"",
        )
        .unwrap();
        assert_eq!(c.supervisor.engage, EngageMode::Always);
        assert_eq!(c.supervisor.after_fault, AfterFault::Land);
        assert_eq!(c.supervisor.controller, Controller::Ppo);
        let c = Config::from_toml_str("[supervisor]\ncontroller = \"model-based\"\n[models]\ndir=\"src\"")
            .unwrap();
        assert_eq!(c.supervisor.params(None).controller, Controller::ModelBased);
        let e =
            Config::from_toml_str("[supervisor]\ncontroller = \"mpc\"\n[models]\ndir=\"src\"").unwrap_err();
        assert!(e.to_string().contains("model-based"), "{e}");
    }

    #[test]
    fn known_fields_are_the_keys_the_file_takes() {
        let fields = known_fields();
        for f in [
            "airframe",
            "link.connect",
            "link.signing_key",
            "models.ort_lib",
            "supervisor.two_motor_error_gain",
            "identify.file",
            "log.record",
        ] {
            assert!(fields.iter().any(|k| k == f), "{f} missing from {fields:?}");
        }
        // Each is a key the parser takes (a wrong type, not an unknown field).
        for f in &fields {
            let text = match f.split_once('.') {
                Some((section, key)) => format!("[{section}]\n{key} = []\n"),
                None => format!("{f} = []\n"),
            };
            let e = FileConfig::parse(&text).unwrap_err();
            assert!(!e.reason.contains("unknown field"), "{f}: {e}");
        }
        // And the example config names none but these.
        let text =
            std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/systemd/propguard.toml")).unwrap();
        let example: toml::Table = toml::from_str(&text).unwrap();
        for (key, value) in &example {
            let keys: Vec<String> = match value.as_table() {
                Some(t) => t.keys().map(|k| format!("{key}.{k}")).collect(),
                None => vec![key.clone()],
            };
            for k in keys {
                assert!(fields.contains(&k), "the example's {k} is not a known field");
            }
        }
    }
}
