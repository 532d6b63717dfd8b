#!/usr/bin/env bash
# The vehicle envelope through MAVLink: N vehicles drawn from the envelope of
# `paper` (core/src/envelope.rs) flown by propguard-sitl in sensor noise and
# 2 m/s gusts, lock-step, with the propguard daemon beside it believing
# `paper`; a pymavlink ground station takes off to 5 m and fails a random
# motor at a random time, and in half the flights its opposite 3–8 s later
# (scripts/demo-daemon.sh flies each one). One JSON line per flight, then a
# summary line for people and the summary JSON last.
#
#   scripts/envelope-flights.sh 40
#   SEED=9101 SPEED=5 scripts/envelope-flights.sh 10
#
# Files: out/envelope-flights/<i>/ (vehicle.toml, truth.csv, daemon.log, …),
# out/envelope-flights/flights.jsonl and summary.json.
set -euo pipefail
cd "$(dirname "$0")/.."
N=${1:?usage: scripts/envelope-flights.sh N}
[[ "$N" =~ ^[1-9][0-9]*$ ]] || { echo "N must be a positive whole number, not '$N'" >&2; exit 2; }
SEED=${SEED:-9001}
export SPEED=${SPEED:-5}
out=out/envelope-flights
mkdir -p "$out"
cargo build --release -q -p propguard-train --bin propguard-train >&2
py=$(scripts/python-env.sh --tests-only)
: > "$out/flights.jsonl"
for ((i = 0; i < N; i++)); do
  dir="$out/$i"
  mkdir -p "$dir"
  target/release/propguard-train vehicle-draw --seed "$SEED" --index "$i" --out "$dir/vehicle.toml"
  # The flight's loss plan, a function of (SEED, i).
  read -r motor fail_at double double_after < <("$py" -c "
import random, sys
r = random.Random($SEED * 100003 + $i)
print(r.randint(1, 4), round(r.uniform(10, 20), 2), 1 if r.random() < 0.5 else 0, round(r.uniform(3, 8), 2))
")
  duration=$("$py" -c "print(round($fail_at + $double * $double_after + 14))")
  if [[ "$double" == 0 ]]; then double=""; fi
  echo "flight $((i + 1))/$N: motor $motor at ${fail_at} s${double:+, its opposite ${double_after} s later}" >&2
  if ! VEHICLE="$dir/vehicle.toml" NOISE=1 SEED="$((SEED + i))" MOTOR="$motor" FAIL_AT="$fail_at" \
    DOUBLE="$double" DOUBLE_AFTER="$double_after" DURATION="$duration" OUT="$dir" PLOT=0 \
    scripts/demo-daemon.sh > "$dir/story.txt" 2> "$dir/run.log"; then
    echo "flight $i: the run failed, see $dir/run.log" >&2
    continue
  fi
  "$py" - "$dir" "$i" "$motor" "$fail_at" "${double:-0}" >> "$out/flights.jsonl" <<'PY'
import json, sys
d, i, motor, fail_at, double = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4]), bool(int(sys.argv[5]))
r = json.loads(open(f"{d}/story.txt").read().strip().splitlines()[-1])
lost = {}
for f in r["faults"]:
    lost.setdefault(f["motor"], f["t_s"])
false = [x for x in r["detections"] if x["motor"] not in lost or x["t_s"] < lost[x["motor"]]]
r.update({"flight": i, "motor": motor, "fail_at_s": fail_at, "double": double,
          "false_faults": false, "vehicle": open(f"{d}/vehicle.toml").read().splitlines()[1][len("# Drawn: "):]})
r["vehicle"] = json.loads(r["vehicle"])
print(json.dumps(r))
PY
  tail -n 1 "$out/flights.jsonl"
done
"$py" - "$out" <<'PY'
import json, statistics, sys
out = sys.argv[1]
fl = [json.loads(l) for l in open(f"{out}/flights.jsonl")]
single = [f for f in fl if not f["double"]]
double = [f for f in fl if f["double"]]
lat = [f["latencies_s"][0] for f in fl if f["latencies_s"]]
errs = [f["max_error_after_m"] for f in single if f["survived"] and f["max_error_after_m"] is not None]
s = {"flights": len(fl),
     "single_loss_flights": len(single), "single_loss_crashes": sum(not f["survived"] for f in single),
     "double_loss_flights": len(double), "double_loss_crashes": sum(not f["survived"] for f in double),
     "false_faults": sum(len(f["false_faults"]) for f in fl),
     "first_loss_named": len(lat),
     "first_latency_s": {"median": statistics.median(lat) if lat else None, "max": max(lat) if lat else None},
     "max_error_after_single_loss_m": {"median": statistics.median(errs) if errs else None,
                                       "max": max(errs) if errs else None}}
json.dump(s, open(f"{out}/summary.json", "w"))
print(f"{s['flights']} envelope vehicles through MAVLink: crashed {s['single_loss_crashes']}/{s['single_loss_flights']} "
      f"after a single loss, {s['double_loss_crashes']}/{s['double_loss_flights']} after a double; "
      f"{s['false_faults']} false faults; first loss named in {len(lat)} "
      f"(median {1e3 * (s['first_latency_s']['median'] or float('nan')):.0f} ms); "
      f"max error after a single loss median {s['max_error_after_single_loss_m']['median'] or float('nan'):.2f} m, "
      f"max {s['max_error_after_single_loss_m']['max'] or float('nan'):.2f} m")
print(json.dumps(s))
PY
