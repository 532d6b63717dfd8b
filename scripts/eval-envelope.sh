#!/usr/bin/env bash
# The in-process campaigns of docs/envelope.md (not part of the test run):
# failure rates of every case on the nominal vehicle and across the envelope
# (500 runs, seed 5001), the tracking spread across the envelope, and the
# complete system with the daemon's shipped settings (eval system: 500 mixed
# flights, then ≈ 20 h on four and ≈ 20 h on three motors). Seeds differ from
# every training and calibration seed. About 25 minutes on 2 cores.
# Output: out/envelope/*.json(l), *.png; one line per campaign on stdout.
# The MAVLink counterpart: scripts/envelope-flights.sh N.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -q -p propguard-train
T=target/release/propguard-train
O=out/envelope
mkdir -p "$O"
line() { tail -n 2 | sed -n 1p; } # sed reads to the end: head would close the pipe under a long JSON line (SIGPIPE, and pipefail stops the script)
for v in nominal envelope; do
  $T eval failure-rate --motors 4 --runs 500 --seed 5001 --vehicle $v --out "$O/fr4_$v.json" | line
  for m in 1 2 3 4; do
    $T eval failure-rate --motors 3 --failed $m --runs 500 --seed 5001 --vehicle $v --out "$O/fr3_m${m}_$v.json" | line
  done
  for p in 1,2 3,4; do
    $T eval failure-rate --motors 2 --failed $p --runs 500 --seed 5001 --vehicle $v --out "$O/fr2_m${p/,/}_$v.json" | line
  done
done
$T eval tracking --motors 3 --failed 1 --runs 64 --seed 1002 --vehicle envelope --out "$O/tracking_3_m1_envelope.json" | line
$T eval system --flights 500 --vehicle nominal --seed 7001 --quiet --out "$O/system_nominal.jsonl" | line
$T eval system --flights 500 --vehicle envelope --seed 7001 --quiet --out "$O/system_envelope.jsonl" | line
$T eval system --flights 600 --vehicle envelope --seed 7201 --double-share 0 --first-loss-s 100,140 \
  --after-loss-s 1 --quiet --out "$O/system_hours_4to3.jsonl" | line
$T eval system --flights 800 --vehicle envelope --seed 7301 --double-share 0 --first-loss-s 5,10 \
  --after-loss-s 120 --quiet --out "$O/system_hours_3to2.jsonl" | line
