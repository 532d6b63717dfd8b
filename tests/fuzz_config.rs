//! Fuzzing the TOML config loader (issue #9, part 1), target `config`:
//! random, structured and mutated TOML → `Config::from_toml_str`.
//! Invariants: no panic, no hang, and either a config whose values are in
//! range or a `ConfigError` naming a field the file has (or a byte of the
//! text). The structured cases are built from `config::known_fields`, the
//! config type's own keys, so a field added to the config is fuzzed and
//! may be named by an error without this file being told (a hand-written
//! list here once missed `supervisor.two_motor_error_gain`).
//!
//! Budget and regressions: see `tests/common/fuzz/mod.rs`; crashes found
//! so far are plain regression tests at the end of this file.

mod common;
#[path = "common/fuzz/mod.rs"]
mod fuzz;

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;

use fuzz::{budget, fuzz, long_budget, wild_f64, Outcome};
use propguard::config::Config;
use propguard::link;
use proptest::prelude::*;
use proptest::test_runner::TestCaseError;

/// Cases: (default run, long run).
const CONFIG: (u32, u32) = (1024, 200_000);

// ================================================================ target: the TOML config loader

/// Every key of the config file as a dotted path, from the config type.
fn known_fields() -> &'static [String] {
    static FIELDS: OnceLock<Vec<String>> = OnceLock::new();
    FIELDS.get_or_init(propguard::config::known_fields)
}

/// Every key of the config file, by section ("" is the top level, first).
fn config_keys() -> &'static [(String, Vec<String>)] {
    static KEYS: OnceLock<Vec<(String, Vec<String>)>> = OnceLock::new();
    KEYS.get_or_init(|| {
        let mut keys = vec![(String::new(), Vec::new())];
        for field in known_fields() {
            let (section, key) = field.split_once('.').unwrap_or(("", field));
            match keys.iter_mut().find(|(s, _)| s == section) {
                Some((_, k)) => k.push(key.to_string()),
                None => keys.push((section.to_string(), vec![key.to_string()])),
            }
        }
        keys
    })
}

/// Strings that mean something to some field (no file here is endless: see
/// the regression tests for /dev/zero).
const CONFIG_STRINGS: &[&str] = &[
    "udp:127.0.0.1:14540",
    "udpout:127.0.0.1:14550",
    "udp:[::1]:5760",
    "udp:127.0.0.1:0",
    "udp:127.0.0.1:65536",
    "udp::1",
    "serial:/dev/ttyS0:921600",
    "serial:/dev/ttyS0:0",
    "serial::57600",
    "serial:",
    "tcp:127.0.0.1:5760",
    "paper",
    "mueller2014",
    "nope",
    "Cargo.toml",
    "missing.toml",
    "onnx",
    "src",
    "/nonexistent",
    "/dev/null",
    "/",
    "",
    "on-fault",
    "always",
    "hold",
    "land",
    "follow",
    "residual",
    "lstm",
    "fused",
    "json",
    "pretty",
    "policy_3.onnx",
    "detector_4to3.onnx",
];

fn toml_value() -> impl Strategy<Value = String> {
    let float = wild_f64().prop_map(|v| {
        if v.is_nan() {
            "nan".to_string()
        } else if v.is_infinite() {
            if v > 0.0 { "inf" } else { "-inf" }.to_string()
        } else {
            format!("{v:?}")
        }
    });
    prop_oneof![
        3 => prop::sample::select(CONFIG_STRINGS.to_vec()).prop_map(|s| toml::Value::String(s.into()).to_string()),
        1 => "\\PC{0,24}".prop_map(|s| toml::Value::String(s).to_string()),
        2 => prop_oneof![
            -5i64..2000,
            prop::sample::select(vec![0i64, 1, 255, 256, 65535, 65536, u32::MAX as i64, i64::MAX, i64::MIN, -1]),
            any::<i64>(),
        ].prop_map(|v| v.to_string()),
        2 => float,
        1 => any::<bool>().prop_map(|b| b.to_string()),
        1 => prop::sample::select(vec!["[]", "[1, 2]", "{ a = 1 }", "1979-05-27T07:32:00Z", "'''x'''", "0x10", "1_000", "+inf", "-nan"])
            .prop_map(String::from),
    ]
}

#[derive(Debug, Clone)]
struct Entry {
    section: usize,
    key: String,
    value: String,
}

fn entry() -> impl Strategy<Value = Entry> {
    (
        0usize..config_keys().len(),
        any::<prop::sample::Index>(),
        prop::bool::weighted(0.05),
        "[a-z_]{1,8}",
        toml_value(),
    )
        .prop_map(|(section, key, unknown, junk, value)| {
            let keys = &config_keys()[section].1;
            let key = if unknown {
                junk
            } else {
                keys[key.index(keys.len())].to_string()
            };
            Entry { section, key, value }
        })
}

/// A config file from entries (most with the committed models folder).
fn render(entries: &[Entry], models_dir: bool) -> String {
    let mut text = String::new();
    for e in entries.iter().filter(|e| e.section == 0) {
        text += &format!("{} = {}\n", e.key, e.value);
    }
    for (s, (name, _)) in config_keys().iter().enumerate().skip(1) {
        text += &format!("[{name}]\n");
        if name == "models" && models_dir && !entries.iter().any(|e| e.section == s && e.key == "dir") {
            text += "dir = \"onnx\"\n";
        }
        for e in entries.iter().filter(|e| e.section == s) {
            text += &format!("{} = {}\n", e.key, e.value);
        }
    }
    text
}

/// A text edit.
#[derive(Debug, Clone)]
enum Edit {
    Delete(usize, usize),
    Insert(usize, String),
    Truncate(usize),
    DuplicateLine(usize),
}

fn edit() -> impl Strategy<Value = Edit> {
    let snippet = prop_oneof![
        prop::sample::select(vec![
            "=", "[", "]", "[[link]]", "\"", "'", "\n", "[link]", "nan", "1e999", "\u{0}", "\\u", "'''", "#",
            ".", "x.y = 1", "= =", "\u{feff}", "\r"
        ])
        .prop_map(String::from),
        "\\PC{1,8}",
    ];
    prop_oneof![
        (any::<usize>(), 1usize..20).prop_map(|(a, n)| Edit::Delete(a, n)),
        (any::<usize>(), snippet).prop_map(|(a, s)| Edit::Insert(a, s)),
        any::<usize>().prop_map(Edit::Truncate),
        any::<usize>().prop_map(Edit::DuplicateLine),
    ]
}

fn apply(text: &str, edits: &[Edit]) -> String {
    let mut chars: Vec<char> = text.chars().collect();
    for e in edits {
        let n = chars.len().max(1);
        match e {
            Edit::Delete(a, len) => {
                let a = a % n;
                let b = (a + len).min(chars.len());
                if a < b {
                    chars.drain(a..b);
                }
            }
            Edit::Insert(a, s) => {
                let a = a % (chars.len() + 1);
                chars.splice(a..a, s.chars());
            }
            Edit::Truncate(a) => chars.truncate(a % n),
            Edit::DuplicateLine(a) => {
                let s: String = chars.iter().collect();
                let lines: Vec<&str> = s.lines().collect();
                if !lines.is_empty() {
                    let k = a % lines.len();
                    let mut out: Vec<&str> = lines.clone();
                    out.insert(k, lines[k]);
                    chars = (out.join("\n") + "\n").chars().collect();
                }
            }
        }
    }
    chars.into_iter().collect()
}

/// The committed example, pointed at the committed models and at files
/// in the working folder instead of the companion computer's.
fn example_config() -> String {
    let text = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("systemd/propguard.toml"))
        .expect("systemd/propguard.toml");
    let text = text
        .replace("\"/usr/share/propguard/onnx\"", "\"onnx\"")
        .replace(
            "\"/var/lib/propguard/identified-model.json\"",
            "\"identified-model.json\"",
        )
        .replace("\"/run/propguard/engagement.json\"", "\"engagement.json\"");
    assert!(text.contains("\n# signing_key = ") && text.contains("\nrequire_signing = false"));
    text
}

/// Every field an error may name.
fn known_field(field: &str) -> bool {
    known_fields().iter().any(|f| f == field) || field == "file"
}

fn check_config(text: &str) -> Result<bool, TestCaseError> {
    match Config::from_toml_str(text) {
        Ok(c) => {
            let l = &c.link;
            let s = &c.supervisor;
            prop_assert!(l.autopilot_system_id != 0 && l.system_id != 0);
            prop_assert!((1..=1000).contains(&l.recv_timeout_ms));
            prop_assert!((10..=60_000).contains(&l.link_timeout_ms));
            prop_assert!((1..=10_000).contains(&l.reclaim_after_ms));
            prop_assert!(l.stream_hz.is_finite() && (10.0..=400.0).contains(&l.stream_hz));
            prop_assert!((10..=1000).contains(&s.stale_after_ms) && s.predict_ms <= 100);
            prop_assert!((1..=100).contains(&s.residual_ticks));
            for v in [
                s.always_engage_height_m,
                s.land_speed_m_s,
                s.residual_threshold,
                s.gyro_noise_rad_s,
            ] {
                prop_assert!(v.is_finite(), "{s:?}");
            }
            // Optional values (a model's unless set) are finite when set.
            let (_, set_shaping): (Vec<_>, Vec<_>) = s.shaping_overrides().into_iter().unzip();
            for v in set_shaping
                .into_iter()
                .chain([s.fused_residual_agree, s.fused_lstm_agree])
                .flatten()
            {
                prop_assert!(v.is_finite(), "{s:?}");
            }
            prop_assert!(c.models.dir.is_dir());
            let back = link::Endpoint::parse(&c.connect.to_string());
            prop_assert_eq!(back, Ok(c.connect.clone()), "the endpoint does not read back");
            Ok(true)
        }
        Err(e) => {
            prop_assert!(!e.reason.trim().is_empty(), "{e:?}");
            let at_byte = e
                .field
                .strip_prefix("at byte ")
                .and_then(|n| n.parse::<usize>().ok())
                .is_some_and(|n| n <= text.len());
            prop_assert!(known_field(&e.field) || at_byte, "unclear field: {e:?}");
            prop_assert!(e.to_string().contains(&e.field));
            Ok(false)
        }
    }
}

#[derive(Debug, Clone)]
enum ConfigCase {
    Arbitrary(String),
    Bytes(Vec<u8>),
    Structured(Vec<Entry>, bool),
    MutatedExample(Vec<Edit>),
    MutatedStructured(Vec<Entry>, Vec<Edit>),
}

fn target_config(cases: u32, random: bool) -> Outcome {
    let example = example_config();
    assert!(
        Config::from_toml_str(&example).is_ok(),
        "the example config validates"
    );
    let strategy = prop_oneof![
        1 => "\\PC{0,200}".prop_map(ConfigCase::Arbitrary),
        1 => prop::collection::vec(any::<u8>(), 0..200).prop_map(ConfigCase::Bytes),
        4 => (prop::collection::vec(entry(), 0..14), prop::bool::weighted(0.9)).prop_map(|(e, d)| ConfigCase::Structured(e, d)),
        3 => prop::collection::vec(edit(), 1..6).prop_map(ConfigCase::MutatedExample),
        2 => (prop::collection::vec(entry(), 0..8), prop::collection::vec(edit(), 1..4)).prop_map(|(e, x)| ConfigCase::MutatedStructured(e, x)),
    ];
    let oks = AtomicU64::new(0);
    let out = fuzz("config", file!(), cases, random, strategy, |case| {
        let text = match &case {
            ConfigCase::Arbitrary(s) => s.clone(),
            ConfigCase::Bytes(b) => String::from_utf8_lossy(b).into_owned(),
            ConfigCase::Structured(e, d) => render(e, *d),
            ConfigCase::MutatedExample(x) => apply(&example, x),
            ConfigCase::MutatedStructured(e, x) => apply(&render(e, true), x),
        };
        if check_config(&text)? {
            oks.fetch_add(1, Ordering::Relaxed);
        }
        Ok(())
    });
    eprintln!(
        "fuzz config: {} texts validated, the rest refused with a field",
        oks.load(Ordering::Relaxed)
    );
    out
}

#[test]
fn fuzz_config() {
    let (cases, random) = budget(CONFIG);
    target_config(cases, random).check();
}

/// The fixed long budget, with a random seed (scripts/robustness.sh):
/// `cargo test --test fuzz_config -- --ignored --nocapture`.
#[test]
#[ignore = "long: minutes; run by hand (see tests/common/fuzz/mod.rs)"]
fn fuzz_long_budget() {
    long_budget(|| vec![target_config(CONFIG.1, true)]);
}

// ================================================================ reproducers of what the fuzzing found

/// `key =` with nothing after it: toml's error has an empty message, and
/// the config error said only "config `at byte 591`: " (found by `config`,
/// truncating the example config).
#[test]
fn a_missing_value_is_an_error_that_says_so() {
    let text = "[link]\nautopilot_system_id =";
    let e = Config::from_toml_str(text).unwrap_err();
    assert!(e.field.starts_with("at byte"), "{e:?}");
    assert!(!e.reason.trim().is_empty(), "{e:?}");
    check_config(&example_config()[..591]).unwrap();
}

/// A key file or airframe file that never ends (`/dev/zero`, a FIFO) was
/// read to the end before anything was checked: start-up ate memory until
/// killed. Only regular files are read now.
#[test]
#[cfg(unix)]
fn an_endless_file_is_refused_not_read() {
    let e = Config::from_toml_str("[link]\nsigning_key = \"/dev/zero\"\n").unwrap_err();
    assert_eq!(e.field, "link.signing_key", "{e}");
    assert!(e.reason.contains("not a regular file"), "{e}");
    let e = Config::from_toml_str("airframe = \"/dev/zero\"\n").unwrap_err();
    assert_eq!(e.field, "airframe", "{e}");
    assert!(e.reason.contains("not a regular file"), "{e}");
}

/// The keys added to `[supervisor]` after this file's hand-written list of
/// keys (`two_motor_error_gain`, the trim gains, …) were "unclear fields"
/// when an error named them (found by `config`'s long budget). The keys
/// now come from the config type.
#[test]
fn an_error_may_name_any_field_of_the_config() {
    for key in [
        "fused_agree_ticks",
        "trim_gain_per_s",
        "horizontal_trim_gain_per_s",
        "two_motor_horizontal_trim_gain_per_s",
        "target_speed_m_s",
        "two_motor_error_gain",
        "two_motor_velocity_lead_s",
    ] {
        let text = format!("[supervisor]\n{key} = 1000\n[models]\ndir = \"onnx\"\n");
        let e = Config::from_toml_str(&text).unwrap_err();
        assert_eq!(e.field, format!("supervisor.{key}"), "{e}");
        check_config(&text).unwrap();
    }
}
