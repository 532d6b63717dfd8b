#!/usr/bin/env bash
# The residual detector's false-alarm campaign over many healthy hours (not
# part of the test run; ≈ 3 min on the 2-core machine): five evaluation seeds,
# each nominal and with model mismatch (inertia +15 %, motor lag 45 ms), 200
# failures and 10 healthy flight-hours each, calibrated on as many hours of
# other seeds (the default). JSON + PNG per campaign under out/residual-seeds/,
# then one line of totals.
set -euo pipefail
cd "$(dirname "$0")/.."
export ORT_DYLIB_PATH=${ORT_DYLIB_PATH:-$(scripts/ort-path.sh)}
cargo build --release -q -p propguard-train
T=target/release/propguard-train
D=out/residual-seeds
mkdir -p "$D"
for seed in ${SEEDS:-2001 2002 2003 2004 2005}; do
  "$T" eval detection --quiet --detector residual --flights 200 --healthy-hours 10 --seed "$seed" \
    --out "$D/nominal_$seed.json" | tail -n 2 | sed -n 1p
  "$T" eval detection --quiet --detector residual --flights 200 --healthy-hours 10 --seed "$seed" \
    --inertia-scale 1.15 --lag-s 0.045 --out "$D/mismatch_$seed.json" | tail -n 2 | sed -n 1p
done
python3 - "$D" <<'PY'
import glob, json, sys
runs = [json.load(open(f)) for f in sorted(glob.glob(sys.argv[1] + "/*.json"))]
hours = sum(r["healthy_hours"] for r in runs)
fa = sum(r["false_alarms"] for r in runs)
found = sum(r["detected"] for r in runs)
failures = sum(r["flights"] for r in runs)
wrong = sum(r["wrong_motor"] for r in runs)
print(json.dumps({"campaigns": len(runs), "healthy_hours": hours, "false_alarms": fa,
                  "failures": failures, "detected": found, "wrong_motor": wrong}))
print(f"{len(runs)} campaigns: {fa} false alarms in {hours:.1f} healthy h; {found}/{failures} failures named, {wrong} wrong")
PY
