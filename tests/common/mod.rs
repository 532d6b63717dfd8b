//! Shared by the root package's integration tests.

#![allow(dead_code)]

/// Whether ONNX Runtime can be loaded (ORT_DYLIB_PATH set). Unset, a test
/// skips with a message — except under scripts/test.sh, which sets
/// PROPGUARD_REQUIRE_ORT because there a skip would hide a broken set-up.
pub fn ort_dylib_set() -> bool {
    if std::env::var_os("ORT_DYLIB_PATH").is_none() {
        assert!(
            std::env::var_os("PROPGUARD_REQUIRE_ORT").is_none(),
            "ORT_DYLIB_PATH is unset but required"
        );
        eprintln!("SKIPPED: ORT_DYLIB_PATH is unset (export ORT_DYLIB_PATH=$(scripts/ort-path.sh))");
        return false;
    }
    true
}

/// `systemd-analyze verify` of the unit `unit` with its ExecStart binary at
/// `binary` (systemd checks that it exists); fails with what it said.
pub fn verify_unit(unit: &std::path::Path, binary: &std::path::Path) {
    let text = std::fs::read_to_string(unit).unwrap();
    let text = text.replace("/usr/bin/propguard", &binary.display().to_string());
    let dir = std::env::temp_dir().join(format!("propguard-unit-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("propguard.service");
    std::fs::write(&path, text).unwrap();
    let out = std::process::Command::new("systemd-analyze")
        .arg("verify")
        .arg(&path)
        .output()
        .unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    assert!(
        out.status.success() && out.stderr.is_empty(),
        "systemd-analyze verify: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}
