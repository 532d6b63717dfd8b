#!/usr/bin/env bash
# The reliability figures as one JSON line (and a line for people): fuzzing
# (long budget, random seed), the faulty-link and process-fault tests, and the
# soak (scripts/soak.sh: PROPGUARD_SOAK_HOURS, default 10, at 100x; 12 flights
# with a failure each). Takes about 15 minutes on 2 cores with the defaults.
#
#   scripts/robustness.sh
#   PROPGUARD_SOAK_HOURS=1 scripts/robustness.sh
#
# Output: out/robustness/{fuzz,faults}.log, out/soak/*.json, out/robustness/summary.json.
set -euo pipefail
cd "$(dirname "$0")/.."
out=out/robustness
mkdir -p "$out"
export ORT_DYLIB_PATH=${ORT_DYLIB_PATH:-$(scripts/ort-path.sh)}
cargo build --release -p propguard --tests >&2
echo "fuzzing (long budget) …" >&2
# Every fuzz target's file (tests/fuzz_*.rs), so that a new one is run too;
# --no-fail-fast: a finding in one target does not skip the others.
fuzz_tests=()
for f in tests/fuzz_*.rs; do fuzz_tests+=(--test "$(basename "$f" .rs)"); done
cargo test -q --release -p propguard --no-fail-fast "${fuzz_tests[@]}" -- --ignored --nocapture fuzz_long_budget \
  > "$out/fuzz.log" 2>&1 || echo "fuzzing found something: $out/fuzz.log" >&2
echo "faulty link and process faults …" >&2
cargo test --release -p propguard --test link_faults --test process_faults -- --test-threads 1 --nocapture \
  > "$out/faults.log" 2>&1 || echo "a fault test failed: $out/faults.log" >&2
echo "soak …" >&2
scripts/soak.sh > /dev/null || echo "the soak failed: out/soak/" >&2
python3 - "$out" <<'PY'
import json, re, sys
out = sys.argv[1]
fuzz = {}
for m in re.finditer(r"^fuzz (\S+): (\d+) executions in ([\d.]+) s, (\d+) finding", open(f"{out}/fuzz.log").read(), re.M):
    fuzz[m[1]] = {"executions": int(m[2]), "seconds": float(m[3]), "findings": int(m[4])}
faults = open(f"{out}/faults.log").read()
results = re.findall(r"^test result: \w+\. (\d+) passed; (\d+) failed", faults, re.M)
passed = sum(int(p) for p, _ in results)
failed = sum(int(f) for _, f in results)
def load(p):
    try:
        return json.loads(open(p).read())
    except (OSError, ValueError):
        return None
healthy, failures = load("out/soak/healthy.json"), load("out/soak/failures.json")
summary = {
    "fuzz": fuzz,
    "fuzz_executions": sum(t["executions"] for t in fuzz.values()),
    "fuzz_findings": sum(t["findings"] for t in fuzz.values()),
    "fault_tests": {"passed": passed, "failed": failed},
    "healthy_hours_without_takeover": healthy and healthy["takeovers"] == 0 and healthy["vehicle_hours"],
    "spurious_commands": healthy and healthy["commands_sent"],
    "rss_mb": healthy and healthy["rss_mb"],
    "failure_flights": failures and {k: failures[k] for k in ("flights", "detected", "wrong_motor", "survived")},
}
json.dump(summary, open(f"{out}/summary.json", "w"))
print(f"fuzz: {summary['fuzz_executions']} executions, {summary['fuzz_findings']} findings; "
      f"link/process fault tests: {passed} passed, {failed} failed; "
      f"healthy soak: {summary['healthy_hours_without_takeover']} h without takeover, "
      f"{summary['spurious_commands']} spurious commands; failure flights: {summary['failure_flights']}",
      file=sys.stderr)
print(json.dumps(summary))
PY
