#!/usr/bin/env bash
# Soak and faulty-link figures of the reliability issue, as JSON lines:
# hours of healthy flight through the real MAVLink path (gusts, noise, a new
# setpoint every 20 s) with zero takeovers and flat RSS, then a run of
# 3-minute flights each losing a random motor at a random time.
#
#   scripts/soak.sh                          # 10 h at 100x, 12 failure flights
#   PROPGUARD_SOAK_HOURS=1 scripts/soak.sh   # shorter
#   PROPGUARD_SOAK_DETECTOR=fused scripts/soak.sh
#
# Output: out/soak/{healthy,failures}.json and the logs beside them.
set -euo pipefail
cd "$(dirname "$0")/.."
out=out/soak
mkdir -p "$out"
export ORT_DYLIB_PATH=${ORT_DYLIB_PATH:-$(scripts/ort-path.sh)}
export PROPGUARD_SOAK_SPEED=${PROPGUARD_SOAK_SPEED:-100}
cargo build --release -p propguard --test soak >&2
run() {
  cargo test -q --release -p propguard --test soak "$1" -- --ignored --exact --nocapture \
    > "$out/$2.log" 2>&1 || { tail -20 "$out/$2.log" >&2; return 1; }
  grep '^{' "$out/$2.log" | tail -1 | tee "$out/$2.json"
}
run soak_healthy_hours healthy
run soak_failure_every_few_minutes failures
