#!/usr/bin/env bash
# The test command of README.md: formatting, lints, every Rust test (the
# end-to-end ones fly the daemon against the SITL over loopback and run the
# policies through ONNX Runtime), and the tests against real peers
# (pymavlink, Python onnxruntime). Sets up what it needs: a venv under
# target/pyenv with the pinned pymavlink and onnxruntime, whose shared
# library the daemon loads (ORT_DYLIB_PATH).
set -euo pipefail
cd "$(dirname "$0")/.."
# A clean checkout gains nothing from incremental caches and CI's disk is
# shared; set CARGO_INCREMENTAL=1 to keep them while iterating.
export CARGO_INCREMENTAL="${CARGO_INCREMENTAL:-0}"

echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== cargo clippy -D warnings"
cargo clippy --workspace --all-targets -- -D warnings
echo "== cargo clippy --features px4-dds (PX4's DDS participant)"
cargo clippy -p propguard --lib --features px4-dds -- -D warnings
echo "== Python environment (pymavlink, onnxruntime)"
scripts/python-env.sh --tests-only >/dev/null
ORT_DYLIB_PATH=$(scripts/ort-path.sh)
export ORT_DYLIB_PATH
export PROPGUARD_REQUIRE_ORT=1
echo "ONNX Runtime: $ORT_DYLIB_PATH"
echo "== Rust tests"
if cargo nextest --version >/dev/null 2>&1; then
  cargo nextest run --workspace --no-fail-fast
else
  cargo test --workspace
fi
echo "== tests with real peers (pymavlink, onnxruntime)"
scripts/python-tests.sh
