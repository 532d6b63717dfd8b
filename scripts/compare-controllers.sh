#!/usr/bin/env bash
# The PPO policies against the model-based controller
# (propguard_core::model_based), side by side in one run, both flown by the
# daemon's decision core: failure rate per case on the paper's starts (the
# nominal vehicle, and vehicles drawn from the envelope of DESIGN.md),
# survivors' median position error and yaw rate, the paper's step scenario,
# and compute per tick (`propguard bench`). Seeds are evaluation seeds
# (1001; the model-based gains were chosen on seed 1).
#
#   scripts/compare-controllers.sh            # 500 starts per case
#   RUNS=100 scripts/compare-controllers.sh
#
# Files: out/compare-controllers/ (one JSON and PNG per evaluation,
# table.md, results.json). Prints the table, then the JSON last.
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${RUNS:-500}
SEED=${SEED:-1001}
[[ "$RUNS" =~ ^[1-9][0-9]*$ ]] || { echo "RUNS must be a positive whole number, not '$RUNS'" >&2; exit 2; }
out=out/compare-controllers
mkdir -p "$out"
cargo build --release -q -p propguard-train --bin propguard-train -p propguard --bin propguard >&2
ORT_DYLIB_PATH=${ORT_DYLIB_PATH:-$(scripts/ort-path.sh)}
export ORT_DYLIB_PATH
for c in ppo model-based; do
  for m in 3 2; do
    for v in nominal envelope; do
      echo "failure rate: $c, $m motors, $v vehicle ($RUNS starts)" >&2
      target/release/propguard-train eval failure-rate --controller "$c" --motors "$m" --vehicle "$v" \
        --runs "$RUNS" --seed "$SEED" --out "$out/failure-$c-$m-$v.json" >/dev/null
    done
    echo "tracking: $c, $m motors" >&2
    target/release/propguard-train eval tracking --controller "$c" --motors "$m" \
      --out "$out/tracking-$c-$m.json" >/dev/null
    echo "bench: $c, $m motors" >&2
    target/release/propguard bench --controller "$c" --motors "$m" --ticks 50000 \
      --out "$out/bench-$c-$m.json" >/dev/null 2>&1
  done
done
python3 - "$out" <<'PY'
import json, sys, pathlib
out = pathlib.Path(sys.argv[1])
load = lambda name: json.loads((out / name).read_text())
rows, results = [], []
for m in (3, 2):
    for v in ("nominal", "envelope"):
        r = {c: load(f"failure-{c}-{m}-{v}.json") for c in ("ppo", "model-based")}
        results.append({"motors": m, "vehicle": v, **{c: {k: r[c][k] for k in ("failure_rate", "runs", "median_final_error_m", "median_final_yaw_rate_rad_s")} for c in r}})
        cell = lambda c: f"{100 * r[c]['failure_rate']:.1f} % ({r[c]['failures']}/{r[c]['runs']})"
        err = lambda c: "–" if r[c]["median_final_error_m"] is None else f"{r[c]['median_final_error_m']:.2f}"
        rows.append(f"| {m} | {v} | failure rate | {cell('ppo')} | {cell('model-based')} |")
        rows.append(f"| {m} | {v} | survivors' median error (m) / yaw rate (rad/s) | {err('ppo')} / {r['ppo']['median_final_yaw_rate_rad_s']:.1f} | {err('model-based')} / {r['model-based']['median_final_yaw_rate_rad_s']:.1f} |")
    t = {c: load(f"tracking-{c}-{m}.json") for c in ("ppo", "model-based")}
    b = {c: load(f"bench-{c}-{m}.json") for c in ("ppo", "model-based")}
    tr = lambda c: f"x {t[c]['max_err_x_m']:.2f} y {t[c]['max_err_y_m']:.2f} z {t[c]['max_err_z_m']:.2f}, yaw {t[c]['max_yaw_rate_rad_s']:.1f} rad/s, {'survived' if t[c]['survived'] else 'crashed'}"
    rows.append(f"| {m} | nominal | step scenario: max error (m) | {tr('ppo')} | {tr('model-based')} |")
    rows.append(f"| {m} | – | tick p50 / p99 (µs) | {b['ppo']['tick_us']['p50']:.1f} / {b['ppo']['tick_us']['p99']:.1f} | {b['model-based']['tick_us']['p50']:.1f} / {b['model-based']['tick_us']['p99']:.1f} |")
    results.append({"motors": m, "tracking": t, "tick_us": {c: b[c]["tick_us"] for c in b}})
table = "| motors | vehicle | measure | PPO | model-based |\n| --- | --- | --- | --- | --- |\n" + "\n".join(rows) + "\n"
(out / "table.md").write_text(table)
(out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
print(table)
print(json.dumps(results))
PY
