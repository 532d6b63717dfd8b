//! `systemd-analyze verify` accepts systemd/propguard.service (with ExecStart
//! pointed at the built binary). Skipped with a message where systemd-analyze
//! is not installed.

mod common;

use std::path::Path;
use std::process::Command;

/// The daemon speaks sd_notify (src/notify.rs): the unit must ask for it and
/// arm the watchdog, or systemd neither waits for READY=1 nor restarts a hung loop.
#[test]
fn the_unit_uses_notify_and_the_watchdog() {
    let unit =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("systemd/propguard.service"))
            .unwrap();
    let has = |line: &str| unit.lines().any(|l| l.trim() == line);
    assert!(has("Type=notify"), "Type=notify missing");
    assert!(has("NotifyAccess=main"), "NotifyAccess=main missing");
    let watchdog = unit
        .lines()
        .find_map(|l| l.trim().strip_prefix("WatchdogSec="))
        .expect("WatchdogSec= missing");
    assert!(!watchdog.is_empty() && watchdog != "0", "WatchdogSec={watchdog}");
    let families = unit
        .lines()
        .find_map(|l| l.trim().strip_prefix("RestrictAddressFamilies="))
        .unwrap_or("");
    assert!(
        families.split_whitespace().any(|f| f == "AF_UNIX"),
        "sd_notify needs AF_UNIX"
    );
}

#[test]
fn the_unit_file_verifies() {
    if Command::new("systemd-analyze").arg("--version").output().is_err() {
        eprintln!("SKIPPED: systemd-analyze is not installed");
        return;
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    common::verify_unit(
        &root.join("systemd/propguard.service"),
        Path::new(env!("CARGO_BIN_EXE_propguard")),
    );
}

/// The reliability issue's bound: `systemd-analyze security` exposure ≤ 2.0
/// (the unit as committed measures 1.5; PrivateNetwork= and the IP and
/// serial access the daemon needs are most of what is left).
#[test]
fn the_units_exposure_is_at_most_2() {
    if Command::new("systemd-analyze").arg("--version").output().is_err() {
        eprintln!("SKIPPED: systemd-analyze is not installed");
        return;
    }
    let unit = Path::new(env!("CARGO_MANIFEST_DIR")).join("systemd/propguard.service");
    let out = Command::new("systemd-analyze")
        .args(["security", "--offline=true", "--no-pager"])
        .arg(&unit)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .find(|l| l.contains("Overall exposure level"))
        .unwrap_or_else(|| panic!("no exposure line: {text}{}", String::from_utf8_lossy(&out.stderr)));
    let score: f64 = line
        .split(':')
        .nth(1)
        .and_then(|s| s.split_whitespace().next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("unreadable: {line}"));
    eprintln!("systemd-analyze security: exposure {score}");
    assert!(score <= 2.0, "{line}");
}
