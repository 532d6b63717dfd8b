//! The Debian package as a user gets it: `scripts/package.sh` packs this
//! build's daemon, the package is unpacked into a temporary root
//! (`dpkg -x`), and the daemon there runs `propguard bench` with no
//! `ORT_DYLIB_PATH` and no Python on its PATH, finding the package's own
//! ONNX Runtime; the unit as installed passes `systemd-analyze verify`.
//! Skipped with a message where dpkg-deb is missing.

use std::path::{Path, PathBuf};
use std::process::Command;

mod common;

fn have(tool: &str) -> bool {
    Command::new(tool).arg("--version").output().is_ok()
}

/// Build the amd64 package of this test build's daemon into `out`.
fn package(out: &Path) -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let built = Command::new(root.join("scripts/package.sh"))
        .args(["--binary", env!("CARGO_BIN_EXE_propguard"), "--out"])
        .arg(out)
        .env("COMPRESSION", "gzip")
        .output()
        .expect("scripts/package.sh runs");
    assert!(
        built.status.success(),
        "scripts/package.sh: {}",
        String::from_utf8_lossy(&built.stderr)
    );
    let deb = PathBuf::from(String::from_utf8_lossy(&built.stdout).trim());
    let version = env!("CARGO_PKG_VERSION");
    assert!(
        deb.ends_with(format!("propguard_{version}_amd64.deb")),
        "{}",
        deb.display()
    );
    deb
}

#[test]
fn the_package_installs_a_daemon_that_finds_its_own_onnx_runtime() {
    if !have("dpkg-deb") || std::env::consts::ARCH != "x86_64" {
        eprintln!("SKIPPED: needs dpkg-deb on x86_64");
        return;
    }
    let dir = std::env::temp_dir().join(format!("propguard-package-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let deb = package(&dir);
    let root = dir.join("root");
    let x = Command::new("dpkg-deb")
        .arg("-x")
        .arg(&deb)
        .arg(&root)
        .status()
        .unwrap();
    assert!(x.success());
    for f in [
        "usr/bin/propguard",
        "usr/lib/propguard/libonnxruntime.so.1.32.0",
        "usr/share/doc/propguard/onnxruntime/LICENSE",
        "usr/share/propguard/onnx/policy_3.onnx",
        "usr/share/propguard/onnx/policy_2.onnx",
        "etc/propguard/propguard.toml",
        "lib/systemd/system/propguard.service",
        "usr/lib/sysusers.d/propguard.conf",
        "usr/lib/tmpfiles.d/propguard.conf",
    ] {
        assert!(root.join(f).is_file(), "{f} missing from the package");
    }
    let control = Command::new("dpkg-deb").arg("-I").arg(&deb).output().unwrap();
    let control = String::from_utf8_lossy(&control.stdout);
    assert!(control.contains("Architecture: amd64"), "{control}");
    let control_dir = dir.join("DEBIAN");
    assert!(Command::new("dpkg-deb")
        .arg("-e")
        .arg(&deb)
        .arg(&control_dir)
        .status()
        .unwrap()
        .success());
    let conffiles = std::fs::read_to_string(control_dir.join("conffiles")).unwrap();
    assert_eq!(
        conffiles.trim(),
        "/etc/propguard/propguard.toml",
        "the config survives an upgrade"
    );
    let postinst = std::fs::read_to_string(control_dir.join("postinst")).unwrap();
    assert!(postinst.contains("systemd-sysusers propguard.conf"), "{postinst}");
    // The daemon as installed: no ORT_DYLIB_PATH, no venv, nothing but a PATH.
    let bench = Command::new(root.join("usr/bin/propguard"))
        .args(["bench", "--ticks", "300", "--models"])
        .arg(root.join("usr/share/propguard/onnx"))
        .env_clear()
        .env("PATH", "/usr/bin:/bin")
        .output()
        .unwrap();
    assert!(
        bench.status.success(),
        "bench: {}",
        String::from_utf8_lossy(&bench.stderr)
    );
    let stdout = String::from_utf8_lossy(&bench.stdout);
    let json: serde_json::Value =
        serde_json::from_str(stdout.lines().last().unwrap_or("")).expect("bench JSON");
    assert_eq!(
        json["onnx_runtime"]["from"], "the package's library folder",
        "{json}"
    );
    assert!(json["tick_us"]["p50"].as_f64().is_some_and(|p| p > 0.0), "{json}");
    // The unit as installed, its binary where the package put it.
    if have("systemd-analyze") {
        common::verify_unit(
            &root.join("lib/systemd/system/propguard.service"),
            &root.join("usr/bin/propguard"),
        );
    } else {
        eprintln!("systemd-analyze is not installed: the installed unit is not verified");
    }
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn an_arm64_package_without_the_rust_target_stops_and_says_how() {
    if !have("dpkg-deb") {
        eprintln!("SKIPPED: needs dpkg-deb");
        return;
    }
    let installed = Command::new("rustup")
        .args(["target", "list", "--installed"])
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).contains("aarch64-unknown-linux-gnu"))
        .unwrap_or(false);
    if installed {
        eprintln!("SKIPPED: the aarch64 target is installed here (scripts/package.sh --arch arm64 builds)");
        return;
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let out = Command::new(root.join("scripts/package.sh"))
        .args(["--arch", "arm64", "--out"])
        .arg(std::env::temp_dir())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("aarch64-unknown-linux-gnu is not installed") && stderr.contains("rustup target add"),
        "{stderr}"
    );
}
