#!/usr/bin/env bash
# Tests against real peers: pymavlink flying the SITL and signing with the
# daemon, and ONNX Runtime checking every exported model. Sets up its own venv (scripts/python-env.sh).
# Run after the Rust tests: test_onnx_models.py reads the references that
# train/tests/onnx_export.rs writes to target/onnx-check/.
set -euo pipefail
cd "$(dirname "$0")/.."
py=$(scripts/python-env.sh --tests-only | tail -n 1)
# The test profile the Rust tests already built them with: no second build
# of every dependency.
cargo build -q --profile test --workspace --bins
"$py" -m pytest -q tests/python
