#!/usr/bin/env bash
# The main demo of README.md on built-in defaults: the built-in flight
# controller takes off to 5 m and loses motor 1 at t = 10 s. Writes the truth
# log to out/demo-truth.csv.
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p out
cargo build --release -p propguard-sitl --bin propguard-sitl
target/release/propguard-sitl demo --log out/demo-truth.csv "$@"
