//! `eval detection --experiment KEY=VALUE`: the switches of measurements
//! that no default run, script or model card needs but that re-measure a
//! choice the detector ships with (the bridging of lost commands and its
//! weight, the yaw left nominal, the rotor-momentum terms, the calibration
//! margins) or fly a vehicle whose motors differ by another spread. One
//! repeatable flag instead of one flag each; a run without it is the
//! default run.

use propguard_core::detect::AlignConfig;

/// The keys of `--experiment`, in the order of its help.
pub const KEYS: [&str; 8] = [
    "bridge_ms",
    "bridged_std_scale",
    "identify_yaw",
    "rotor_terms",
    "efficiency_spread",
    "threshold_margin",
    "lstm_margin",
    "model_uncertainty",
];

/// What the experiment switches set; [`Default`] is a run without `--experiment`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Experiments {
    /// Longest lost-command hole bridged by interpolation (ms; 0: none).
    pub bridge_ms: f64,
    /// The residual std's multiplier on intervals a bridged command reaches.
    pub bridged_std_scale: f64,
    /// Identify the yaw axis too.
    pub identify_yaw: bool,
    /// The rotor-momentum terms in the residual model.
    pub rotor_terms: bool,
    /// The real vehicle's per-motor efficiency spread (±, fraction).
    pub efficiency_spread: f64,
    /// Residual threshold = largest healthy calibration score × this.
    pub threshold_margin: f64,
    /// Fusion: the LSTM's agreement threshold = largest healthy calibration log-odds + this.
    pub lstm_margin: f64,
    /// The residual model judges with the shipped model uncertainty
    /// (`ResidualSettings::SHIPPED.uncertainty`), as the daemon does.
    pub model_uncertainty: bool,
}

impl Default for Experiments {
    fn default() -> Self {
        Experiments {
            bridge_ms: AlignConfig::default().max_bridged_hole_s * 1e3,
            bridged_std_scale: AlignConfig::default().bridged_std_scale,
            identify_yaw: false,
            rotor_terms: true,
            efficiency_spread: 0.05,
            threshold_margin: 1.25,
            lstm_margin: 1.0,
            model_uncertainty: true,
        }
    }
}

/// One `--experiment KEY=VALUE`, its value checked.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Setting {
    /// `bridge_ms`.
    BridgeMs(f64),
    /// `bridged_std_scale`.
    BridgedStdScale(f64),
    /// `identify_yaw`.
    IdentifyYaw(bool),
    /// `rotor_terms`.
    RotorTerms(bool),
    /// `efficiency_spread`.
    EfficiencySpread(f64),
    /// `threshold_margin`.
    ThresholdMargin(f64),
    /// `lstm_margin`.
    LstmMargin(f64),
    /// `model_uncertainty`.
    ModelUncertainty(bool),
}

impl Setting {
    /// The setting's key.
    pub fn key(self) -> &'static str {
        match self {
            Setting::BridgeMs(_) => "bridge_ms",
            Setting::BridgedStdScale(_) => "bridged_std_scale",
            Setting::IdentifyYaw(_) => "identify_yaw",
            Setting::RotorTerms(_) => "rotor_terms",
            Setting::EfficiencySpread(_) => "efficiency_spread",
            Setting::ThresholdMargin(_) => "threshold_margin",
            Setting::LstmMargin(_) => "lstm_margin",
            Setting::ModelUncertainty(_) => "model_uncertainty",
        }
    }
}

/// A number of `key`, finite and `ok`, else an error that names the key and what it takes.
fn number(key: &str, value: &str, ok: fn(f64) -> bool, takes: &str) -> Result<f64, String> {
    match value.parse::<f64>() {
        Ok(v) if v.is_finite() && ok(v) => Ok(v),
        _ => Err(format!("{key} takes {takes}, not `{value}`")),
    }
}

/// `true` or `false` for `key`.
fn boolean(key: &str, value: &str) -> Result<bool, String> {
    match value {
        "true" => Ok(true),
        "false" => Ok(false),
        _ => Err(format!("{key} takes true or false, not `{value}`")),
    }
}

/// Parse one `KEY=VALUE` (clap's value parser of `--experiment`).
pub fn parse_setting(s: &str) -> Result<Setting, String> {
    let known = || KEYS.join(", ");
    let Some((key, value)) = s.split_once('=') else {
        return Err(format!("expected KEY=VALUE, not `{s}` (keys: {})", known()));
    };
    let (key, value) = (key.trim(), value.trim());
    match key {
        "bridge_ms" => number(
            key,
            value,
            |v| (0.0..=100.0).contains(&v),
            "milliseconds in 0..=100",
        )
        .map(Setting::BridgeMs),
        "bridged_std_scale" => number(key, value, |v| v >= 1.0, "a number ≥ 1").map(Setting::BridgedStdScale),
        "identify_yaw" => boolean(key, value).map(Setting::IdentifyYaw),
        "rotor_terms" => boolean(key, value).map(Setting::RotorTerms),
        "efficiency_spread" => number(key, value, |v| (0.0..0.5).contains(&v), "a fraction in [0, 0.5)")
            .map(Setting::EfficiencySpread),
        "threshold_margin" => number(key, value, |v| v >= 1.0, "a factor ≥ 1").map(Setting::ThresholdMargin),
        "lstm_margin" => number(key, value, |v| v >= 0.0, "log-odds ≥ 0").map(Setting::LstmMargin),
        "model_uncertainty" => boolean(key, value).map(Setting::ModelUncertainty),
        _ => Err(format!("unknown key `{key}`; known keys: {}", known())),
    }
}

impl Experiments {
    /// The default run with `settings` applied; a key given twice is an error.
    pub fn from_settings(settings: &[Setting]) -> anyhow::Result<Self> {
        let mut x = Experiments::default();
        for (i, s) in settings.iter().enumerate() {
            anyhow::ensure!(
                settings[..i].iter().all(|p| p.key() != s.key()),
                "--experiment {} given twice (each key at most once)",
                s.key()
            );
            match *s {
                Setting::BridgeMs(v) => x.bridge_ms = v,
                Setting::BridgedStdScale(v) => x.bridged_std_scale = v,
                Setting::IdentifyYaw(v) => x.identify_yaw = v,
                Setting::RotorTerms(v) => x.rotor_terms = v,
                Setting::EfficiencySpread(v) => x.efficiency_spread = v,
                Setting::ThresholdMargin(v) => x.threshold_margin = v,
                Setting::LstmMargin(v) => x.lstm_margin = v,
                Setting::ModelUncertainty(v) => x.model_uncertainty = v,
            }
        }
        Ok(x)
    }
}

/// The long help of `--experiment`: every key, what it takes and its default.
pub fn help() -> String {
    let d = Experiments::default();
    let lines = [
        (
            format!("bridge_ms={}", d.bridge_ms),
            "longest lost-command hole bridged by interpolation (ms, 0..=100; 0: none, \
             the old command held and not judged); with --sample-loss",
        ),
        (
            format!("bridged_std_scale={}", d.bridged_std_scale),
            "the residual std's multiplier (≥ 1) on intervals a bridged command reaches",
        ),
        (
            format!("identify_yaw={}", d.identify_yaw),
            "identify the yaw axis too (the daemon does not: its closed-loop yaw fit is \
             biased, see `IdentifyConfig::identify_yaw`)",
        ),
        (
            format!("rotor_terms={}", d.rotor_terms),
            "false: leave the rotor-momentum terms out of the residual model",
        ),
        (
            format!("efficiency_spread={}", d.efficiency_spread),
            "the real vehicle's per-motor efficiency spread (±, fraction in [0, 0.5))",
        ),
        (
            format!("threshold_margin={}", d.threshold_margin),
            "residual threshold = largest healthy calibration score × this (≥ 1)",
        ),
        (
            format!("lstm_margin={}", d.lstm_margin),
            "fusion: the LSTM's agreement threshold = largest healthy calibration log-odds \
             + this (≥ 0)",
        ),
        (
            format!("model_uncertainty={}", d.model_uncertainty),
            "false: judge with the gyro noise alone, not the shipped model uncertainty \
             (the detector before 2026-12-23)",
        ),
    ];
    let mut text = String::from(
        "Experiment switch KEY=VALUE, repeatable (each key at most once); without it, the \
         default run. Keys, with their defaults:\n",
    );
    for (key, what) in lines {
        text.push_str(&format!("  {key:<24} {what}\n"));
    }
    text.push_str("e.g. --sample-loss 0.05 --experiment bridge_ms=0 --experiment bridged_std_scale=2");
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_setting_is_the_default_run() {
        let x = Experiments::from_settings(&[]).unwrap();
        assert_eq!(x, Experiments::default());
        assert_eq!(x.bridge_ms * 1e-3, AlignConfig::default().max_bridged_hole_s);
        assert_eq!(x.bridged_std_scale, AlignConfig::default().bridged_std_scale);
        assert!(!x.identify_yaw && x.rotor_terms);
        assert_eq!(
            (x.efficiency_spread, x.threshold_margin, x.lstm_margin),
            (0.05, 1.25, 1.0)
        );
    }

    #[test]
    fn every_key_parses_and_applies() {
        let settings: Vec<Setting> = [
            "bridge_ms=0",
            "bridged_std_scale=2",
            "identify_yaw=true",
            "rotor_terms=false",
            "efficiency_spread=0",
            "threshold_margin=1.5",
            " lstm_margin = 0.5 ",
            "model_uncertainty=false",
        ]
        .iter()
        .map(|s| parse_setting(s).unwrap())
        .collect();
        let keys: Vec<&str> = settings.iter().map(|s| s.key()).collect();
        assert_eq!(keys, KEYS);
        let x = Experiments::from_settings(&settings).unwrap();
        assert_eq!(
            x,
            Experiments {
                bridge_ms: 0.0,
                bridged_std_scale: 2.0,
                identify_yaw: true,
                rotor_terms: false,
                efficiency_spread: 0.0,
                threshold_margin: 1.5,
                lstm_margin: 0.5,
                model_uncertainty: false,
            }
        );
    }

    #[test]
    fn an_unknown_key_is_named_with_the_known_ones() {
        for bad in ["bridge=5", "lstm_ticks=3", "=1"] {
            let e = parse_setting(bad).unwrap_err();
            assert!(e.contains("unknown key"), "{e}");
            assert!(KEYS.iter().all(|k| e.contains(k)), "{e}");
        }
        let e = parse_setting("identify_yaw").unwrap_err();
        assert!(e.contains("KEY=VALUE") && e.contains("bridge_ms"), "{e}");
    }

    #[test]
    fn a_bad_value_is_refused_by_key() {
        for bad in [
            "bridge_ms=101",
            "bridge_ms=-1",
            "bridge_ms=NaN",
            "bridge_ms=",
            "bridged_std_scale=0.5",
            "bridged_std_scale=inf",
            "identify_yaw=1",
            "rotor_terms=no",
            "efficiency_spread=0.5",
            "threshold_margin=0.9",
            "lstm_margin=-0.1",
            "lstm_margin=x",
            "model_uncertainty=0",
        ] {
            let e = parse_setting(bad).unwrap_err();
            let key = bad.split('=').next().unwrap();
            assert!(e.starts_with(key) && e.contains("takes"), "{bad}: {e}");
        }
    }

    #[test]
    fn a_key_given_twice_is_an_error() {
        let twice = [
            Setting::BridgeMs(0.0),
            Setting::LstmMargin(1.0),
            Setting::BridgeMs(10.0),
        ];
        let e = Experiments::from_settings(&twice).unwrap_err().to_string();
        assert!(e.contains("bridge_ms") && e.contains("twice"), "{e}");
    }

    #[test]
    fn the_help_lists_every_key_with_its_default() {
        let help = help();
        for key in KEYS {
            assert!(help.contains(&format!("  {key}=")), "{key} missing: {help}");
        }
        // Each listed default parses back to the default run.
        let defaults: Vec<Setting> = help
            .lines()
            .filter_map(|l| l.strip_prefix("  "))
            .map(|l| parse_setting(l.split_whitespace().next().unwrap()).unwrap())
            .collect();
        assert_eq!(defaults.len(), KEYS.len());
        assert_eq!(
            Experiments::from_settings(&defaults).unwrap(),
            Experiments::default()
        );
    }
}
