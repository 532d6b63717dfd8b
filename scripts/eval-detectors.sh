#!/usr/bin/env bash
# The detectors' evaluation campaign behind docs/results.md's detector tables (not part
# of the test run; ≈ 4 h on the 2-core machine, the 3→2 LSTM's 10 h alone
# ≈ 80 min): the LSTM detectors of onnx/ and the residual detector side by
# side over the same held-out flights (seeds 2001–2003; the detectors were
# trained and calibrated on seeds 101–114), each writing JSON + PNG under
# out/eval/. HOURS scales the healthy flight-hours of the 10 h campaigns.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -q -p propguard-train
T=target/release/propguard-train
mkdir -p out/eval
HOURS=${HOURS:-10}
run() { "$T" eval detection --quiet "$@" | tail -n 2 | sed -n 1p; }
for d in lstm residual; do
  run --detector $d --seed 2001 --stage 4to3 --regime fc --flights 200 --healthy-hours "$HOURS" \
    --out "out/eval/detection_${d}_4to3_fc.json"
  run --detector $d --seed 2001 --stage 4to3 --regime fc --flights 200 --healthy-hours "$HOURS" \
    --inertia-scale 1.15 --lag-s 0.045 --out "out/eval/detection_${d}_4to3_fc_mismatch.json"
  run --detector $d --seed 2001 --stage 4to3 --regime fc --paper-step --flights 200 --healthy-hours 0 \
    --out "out/eval/detection_${d}_4to3_paper_step.json"
  run --detector $d --seed 2001 --stage 4to3 --regime policy --flights 200 --healthy-hours 2 \
    --out "out/eval/detection_${d}_4to3_policy.json"
  # A ground station's setpoints, and the same on the MAVLink soak's timing.
  run --detector $d --seed 2005 --stage 4to3 --regime fc --setpoints gcs --flights 100 --healthy-hours 1 \
    --out "out/eval/detection_${d}_4to3_fc_gcs.json"
  run --detector $d --seed 2006 --stage 4to3 --regime fc --setpoints soak --flights 20 --healthy-hours 1 \
    --out "out/eval/detection_${d}_4to3_fc_soak.json"
  run --detector $d --seed 2002 --stage 3to2 --regime policy --flights 200 --healthy-hours "$HOURS" \
    --unshaped-targets --out "out/eval/detection_${d}_3to2_policy.json"
  # 600 healthy flights of 60 s hold 9.77 airborne h; one more hour on new flights.
  run --detector $d --seed 2004 --stage 3to2 --regime policy --flights 0 --healthy-hours 1 \
    --unshaped-targets --out "out/eval/detection_${d}_3to2_policy_healthy.json"
  run --detector $d --seed 2003 --stage 3to2 --regime policy --flights 100 --healthy-hours 3 \
    --out "out/eval/detection_${d}_3to2_policy_shaped.json"
done
