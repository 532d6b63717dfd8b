//! Shared by the root package's integration tests.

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
