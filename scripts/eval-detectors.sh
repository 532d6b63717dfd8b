#!/usr/bin/env bash
# The detectors' evaluation campaign (not part of the test run; ≈ 1 h on the
# 2-core machine): the LSTM detectors of onnx/ and the residual detector side
# by side over the same held-out flights (seed 2001; the detectors were
# trained and calibrated on seeds 101–103), each writing JSON + PNG under
# out/eval/. HOURS scales the healthy flight-hours of the 4→3 FC campaign.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -q -p propguard-train
T=target/release/propguard-train
mkdir -p out/eval
HOURS=${HOURS:-10}
run() { "$T" eval detection --quiet --seed 2001 "$@" | tail -n 2 | head -n 1; }
for d in lstm residual; do
  run --detector $d --stage 4to3 --regime fc --flights 1000 --healthy-hours "$HOURS" --out "out/eval/detection_${d}_4to3_fc.json"
  run --detector $d --stage 4to3 --regime fc --paper-step --flights 200 --healthy-hours 0 --out "out/eval/detection_${d}_4to3_paper_step.json"
  run --detector $d --stage 4to3 --regime policy --flights 500 --healthy-hours 2 --out "out/eval/detection_${d}_4to3_policy.json"
  run --detector $d --stage 3to2 --regime policy --flights 500 --healthy-hours 3 --out "out/eval/detection_${d}_3to2_policy.json"
done
