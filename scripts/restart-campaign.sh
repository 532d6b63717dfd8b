#!/usr/bin/env bash
# The daemon's death while engaged, measured: KILLS SIGKILLs at random times
# while the daemon flies three (half) or two (half) motors of the SITL in
# real time, each followed by a restart as the shipped unit does it
# (systemd/propguard.service RestartSec), and HEALTHY SIGKILLs and restarts
# of a healthy hover. One JSON line per flight, then a summary line (JSON)
# and one for people; all in out/restart-campaign/.
#
#   scripts/restart-campaign.sh                 # 20 kills, 20 healthy restarts, seed 3101
#   KILLS=4 HEALTHY=2 SEED=7 scripts/restart-campaign.sh
#   NOISE=1 scripts/restart-campaign.sh        # the kills in sensor noise and 2 m/s gusts
#
# PARALLEL flights at a time (default 2). About 20 s of real time per flight.
set -euo pipefail
cd "$(dirname "$0")/.."
export KILLS=${KILLS:-20} HEALTHY=${HEALTHY:-20} SEED=${SEED:-3101} PARALLEL=${PARALLEL:-2} NOISE=${NOISE:-0}
export ORT_DYLIB_PATH=${ORT_DYLIB_PATH:-$(scripts/ort-path.sh)}
out=${OUT:-out/restart-campaign}
mkdir -p "$out"
cargo test --release -p propguard --test restart_engaged -- --ignored --exact restart_campaign \
  --nocapture --test-threads 1 2>"$out/stderr.log" | grep -oE '\{.*\}$|restart campaign.*' | tee "$out/flights.jsonl"
tail -n 1 "$out/flights.jsonl" | grep -q '^restart campaign' || { echo "campaign failed: $out/stderr.log" >&2; exit 1; }
