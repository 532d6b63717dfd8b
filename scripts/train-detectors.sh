#!/usr/bin/env bash
# Reproduce the committed LSTM detectors (onnx/detector_4to3.onnx,
# onnx/detector_3to2.onnx): datasets (seeds 101–116, minutes) then training
# with a debounce calibrated on the validation flights (≈ 15–45 min each on
# the 2-core machine; checkpoints every epoch in out/det/run_*, continue an
# interrupted run by adding --resume). The 4→3 detector learns from both
# regimes (built-in FC and 4-motor policy flying); 3→2 from the 3-motor policy.
# The committed 4→3 model's policy flights were flown before the daemon's
# target shaping (--unshaped-targets); the 3→2 model's with it.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -q -p propguard-train
T=target/release/propguard-train
D=out/det
mkdir -p "$D"
$T detector dataset --stage 4to3 --regime fc --flights 1000 --healthy-flights 200 --seed 101 --out $D/ds_4to3_fc.pgds
$T detector dataset --stage 4to3 --regime policy --flights 500 --healthy-flights 60 --seed 102 --unshaped-targets --out $D/ds_4to3_policy.pgds
# Randomized vehicles (each flight its own inertia and motor lag), so that an
# unfamiliar vehicle is not taken for a fault.
SPREAD="--inertia-range 0.85,1.2 --lag-range-s 0.025,0.05"
$T detector dataset --stage 4to3 --regime fc --flights 400 --healthy-flights 300 --seed 104 $SPREAD --out $D/ds_4to3_fc_spread.pgds
$T detector dataset --stage 4to3 --regime policy --flights 200 --healthy-flights 60 --seed 105 $SPREAD --unshaped-targets --out $D/ds_4to3_policy_spread.pgds
$T detector dataset --stage 3to2 --regime policy --flights 800 --healthy-flights 150 --seed 103 --out $D/ds_3to2_policy.pgds
$T detector dataset --stage 3to2 --regime policy --flights 400 --healthy-flights 300 --seed 107 $SPREAD --out $D/ds_3to2_policy_spread.pgds
# Healthy-only flights (new seeds) for the hard-negative fine-tune below.
$T detector dataset --stage 4to3 --regime fc --flights 0 --healthy-flights 300 --seed 110 $SPREAD --out $D/ds_4to3_fc_healthy_spread.pgds
$T detector dataset --stage 4to3 --regime fc --flights 0 --healthy-flights 150 --seed 111 --out $D/ds_4to3_fc_healthy.pgds
$T detector dataset --stage 4to3 --regime policy --flights 0 --healthy-flights 100 --seed 112 $SPREAD --out $D/ds_4to3_policy_healthy_spread.pgds
$T detector dataset --stage 3to2 --regime policy --flights 0 --healthy-flights 200 --seed 113 $SPREAD --out $D/ds_3to2_policy_healthy_spread.pgds
$T detector dataset --stage 3to2 --regime policy --flights 0 --healthy-flights 100 --seed 114 --out $D/ds_3to2_policy_healthy.pgds
# A ground station's setpoints (a point anywhere within ±3 m, 3–7 m up), which
# the steps of the FC datasets above do not ask for.
$T detector dataset --stage 4to3 --regime fc --setpoints gcs --flights 300 --healthy-flights 300 --seed 116 $SPREAD --out $D/ds_4to3_fc_gcs_spread.pgds
# The 4→3 model in three steps: a base model on the four datasets, a
# fine-tune of it on all seven with the 20,000 healthy windows it scores
# most like a fault added (hard negatives), then one epoch more with the
# ground station's flights and their hard negatives.
$T detector train --dataset $D/ds_4to3_fc.pgds --dataset $D/ds_4to3_policy.pgds \
  --dataset $D/ds_4to3_fc_spread.pgds --dataset $D/ds_4to3_policy_spread.pgds --epochs 4 --seed 1 \
  --out $D/detector_4to3_base.onnx --run-dir $D/run_4to3 "$@"
$T detector train --dataset $D/ds_4to3_fc.pgds --dataset $D/ds_4to3_policy.pgds \
  --dataset $D/ds_4to3_fc_spread.pgds --dataset $D/ds_4to3_policy_spread.pgds \
  --dataset $D/ds_4to3_fc_healthy_spread.pgds --dataset $D/ds_4to3_fc_healthy.pgds \
  --dataset $D/ds_4to3_policy_healthy_spread.pgds \
  --init $D/detector_4to3_base.onnx --hard-negatives 20000 --mine-stride 10 --epochs 2 --lr 5e-4 --seed 1 \
  --out $D/detector_4to3_hn.onnx --run-dir $D/run_4to3_hn "$@"
$T detector train --dataset $D/ds_4to3_fc.pgds --dataset $D/ds_4to3_policy.pgds \
  --dataset $D/ds_4to3_fc_spread.pgds --dataset $D/ds_4to3_policy_spread.pgds --dataset $D/ds_4to3_fc_gcs_spread.pgds \
  --init $D/detector_4to3_hn.onnx --hard-negatives 20000 --mine-stride 20 --epochs 1 --lr 5e-4 --seed 1 \
  --out onnx/detector_4to3.onnx --run-dir $D/run_4to3_gcs "$@"
# The 3→2 model the same way: base on two datasets, fine-tune on four.
$T detector train --dataset $D/ds_3to2_policy.pgds --dataset $D/ds_3to2_policy_spread.pgds --epochs 4 --seed 1 \
  --out $D/detector_3to2_base.onnx --run-dir $D/run_3to2 "$@"
$T detector train --dataset $D/ds_3to2_policy.pgds --dataset $D/ds_3to2_policy_spread.pgds \
  --dataset $D/ds_3to2_policy_healthy_spread.pgds --dataset $D/ds_3to2_policy_healthy.pgds \
  --init $D/detector_3to2_base.onnx --hard-negatives 10000 --mine-stride 10 --epochs 2 --lr 5e-4 --seed 1 \
  --out onnx/detector_3to2.onnx --run-dir $D/run_3to2_hn "$@"
