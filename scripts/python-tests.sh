#!/usr/bin/env bash
# Tests against real peers: pymavlink flying the SITL and signing with the
# daemon, and ONNX Runtime checking every exported model. Sets up its own venv (scripts/python-env.sh).
# Run after the Rust tests: test_onnx_models.py reads the references that
# train/tests/onnx_export.rs writes to target/onnx-check/.
set -euo pipefail
cd "$(dirname "$0")/.."
py=$(scripts/python-env.sh --tests-only | tail -n 1)
# The binaries as the Rust tests built them (same profile and features):
# after the Rust tests nothing is compiled a second time.
cargo test -q --workspace --no-run
"$py" -m pytest -q tests/python
