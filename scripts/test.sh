#!/usr/bin/env bash
# The test command of README.md: formatting, lints, every Rust test, and the
# tests against real MAVLink peers (pymavlink). Sets up what it needs.
set -euo pipefail
cd "$(dirname "$0")/.."

echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== cargo clippy -D warnings"
cargo clippy --workspace --all-targets -- -D warnings
echo "== Rust tests"
if cargo nextest --version >/dev/null 2>&1; then
  cargo nextest run --workspace --no-fail-fast
else
  cargo test --workspace
fi
if [ -x scripts/python-tests.sh ]; then
  echo "== tests with real MAVLink peers (pymavlink)"
  scripts/python-tests.sh
fi
