#!/usr/bin/env bash
# The policies' evaluation campaign (not part of the test run): the paper's
# failure rate over 500 random SO(3) starts for every failure case, and the
# step-tracking scenario, each writing JSON + PNG under out/eval/.
# Seeds differ from every training seed. The two-motor policy is also flown
# for 60 s (beyond the paper), where a policy that cannot hold its steady
# spin shows.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -q -p propguard-train
T=target/release/propguard-train
mkdir -p out/eval
RUNS=${RUNS:-500}
$T eval failure-rate --motors 4 --runs "$RUNS" --seed 1001 --out out/eval/failure_rate_4.json | tail -n 2 | sed -n 1p
for m in 1 2 3 4; do
  $T eval failure-rate --motors 3 --failed "$m" --runs "$RUNS" --seed 1001 --out "out/eval/failure_rate_3_m$m.json" | tail -n 2 | sed -n 1p
done
for pair in 1,2 3,4; do
  $T eval failure-rate --motors 2 --failed "$pair" --runs "$RUNS" --seed 1001 --out "out/eval/failure_rate_2_m${pair/,/}.json" | tail -n 2 | sed -n 1p
  # Beyond the paper's 10 s: a vehicle must hold its spin until it lands.
  $T eval failure-rate --motors 2 --failed "$pair" --runs "$RUNS" --seed 1001 --flight-s 60 --out "out/eval/failure_rate_2_m${pair/,/}_60s.json" | tail -n 2 | sed -n 1p
done
$T eval tracking --motors 4 --seed 1002 --out out/eval/tracking_4.json | tail -n 2 | sed -n 1p
for m in 1 2 3 4; do
  $T eval tracking --motors 3 --failed "$m" --seed 1002 --out "out/eval/tracking_3_m$m.json" | tail -n 2 | sed -n 1p
done
for pair in 1,2 3,4; do
  $T eval tracking --motors 2 --failed "$pair" --seed 1002 --out "out/eval/tracking_2_m${pair/,/}.json" | tail -n 2 | sed -n 1p
done
# The same step flown from 64 take-off headings (the single flight above
# faces north and has no random part, so it is the flight the shaping was
# tuned on): the spread of the errors, and how many flights meet the target.
$T eval tracking --motors 4 --runs 64 --seed 1002 --out out/eval/tracking_spread_4.json | tail -n 2 | sed -n 1p
for m in 1 2 3 4; do
  $T eval tracking --motors 3 --failed "$m" --runs 64 --seed 1002 --out "out/eval/tracking_spread_3_m$m.json" | tail -n 2 | sed -n 1p
done
for pair in 1,2 3,4; do
  $T eval tracking --motors 2 --failed "$pair" --runs 64 --seed 1002 --out "out/eval/tracking_spread_2_m${pair/,/}.json" | tail -n 2 | sed -n 1p
done
