#!/usr/bin/env bash
# PropGuard against ArduCopter SITL (quadrotor X), with ArduPilot taking the
# daemon's motor commands through ardupilot/propguard_bridge.lua.
#
# Usage:
#   ARDUPILOT_DIR=/path/to/ardupilot scripts/ardupilot-sitl.sh [RUN ...]
#     RUN = healthy[:HOVER_S]        GUIDED, take off to 10 m, hover
#         | fail:MOTOR[:HOVER_S]     take off, hover, then a hidden loss of MOTOR
#                                    (SIM_ENGINE_MUL=0, SIM_ENGINE_FAIL=its servo bit)
#         | random:N                 N failures at random motors (1-4) after a
#                                    random hover (HOVER_MIN..HOVER_MAX s), from SEED
#         | bridge                   no flight: a pymavlink sender checks the Lua
#                                    bridge (outputs follow, bad messages ignored,
#                                    lapse after the timeout); no daemon
#     default: healthy:30 fail:1:15 fail:2:15 fail:3:15 fail:4:15
#   BASELINE=1       ArduPilot alone (no daemon): its own warnings and the crash.
#   SEED=N           seed of random:N (default 1); HOVER_MIN/HOVER_MAX (5/20 s).
#   PROPGUARD        the daemon (default target/release/propguard).
#   CONFIG           a TOML file for the daemon (--config), optional.
#   DAEMON_ARGS      extra daemon flags (word-split; default "--engage on-fault
#                    --models onnx/ardupilot_quadx": recovery with the policy
#                    trained for ardupilot_quadx, README's flags). Detect only:
#                    DAEMON_ARGS="--engage never".
#   AIRFRAME         daemon airframe (preset or TOML; default
#                    airframes/ardupilot_quadx.toml; empty: the CONFIG file's).
#   AUTOPILOT        daemon --autopilot (default ardupilot; empty: none given).
#   IDENTIFY_FILE    the daemon's identified residual model, kept across runs
#                    like on one vehicle (default $OUT/identified-model.json;
#                    empty: none).
#   RETRIES          reruns of a run whose ArduPilot died before the failure
#                    was injected (default 1; SITL rarely dies at boot).
#   POST_S           seconds watched after a failure (default 12).
#   CRASH_CHECK      FS_CRASH_CHECK (default: 0 with the daemon, 1 = ArduPilot's
#                    default in BASELINE=1): ArduPilot's crash check disarms a
#                    vehicle that is >30 deg off its attitude target for 2 s,
#                    which is what a quad flying on 3 motors is (yaw spins).
# Needs: a built ArduCopter SITL ($ARDUPILOT_DIR/build/sitl/bin/arducopter, see
# docs/ardupilot.md), Python with pymavlink (PYTHON, default
# target/pyenv/bin/python from scripts/python-env.sh), and for the daemon the
# release binary and ONNX Runtime (ORT_DYLIB_PATH, default scripts/ort-path.sh).
# Prints one JSON line per run and a summary JSON line last; OUT (default
# out/ardupilot-sitl) keeps every run's ArduPilot console, daemon log and JSON.
#
# Wiring (all loopback, no TCP port opened; ArduPilot's udpclient ports send
# from an ephemeral port, so something must listen where they send):
#   SERIAL0 (ground)  --serial0 udpclient:127.0.0.1:14550  -> mission client
#                     (pymavlink udpin:127.0.0.1:14550): modes, arm, take-off,
#                     SIM_ENGINE_* failure injection, 50-100 Hz telemetry.
#   SERIAL1 (onboard) --serial1 udpclient:127.0.0.1:14560  -> tap (the mission
#                     client's thread, counts and timestamps both ways)
#                     <- 127.0.0.1:14561 <- daemon (--connect udp:127.0.0.1:14561
#                     --autopilot ardupilot --airframe airframes/ardupilot_quadx.toml)
#   SERIAL2 off (SERIAL2_PROTOCOL=-1).
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$(pwd)

: "${ARDUPILOT_DIR:?set ARDUPILOT_DIR to an ArduPilot source tree with build/sitl built}"
AP_BIN="$ARDUPILOT_DIR/build/sitl/bin/arducopter"
AP_DEFAULTS="$ARDUPILOT_DIR/Tools/autotest/default_params/copter.parm"
[[ -x "$AP_BIN" ]] || { echo "no $AP_BIN: build ArduCopter SITL first (docs/ardupilot.md)" >&2; exit 2; }
[[ -f "$AP_DEFAULTS" ]] || { echo "no $AP_DEFAULTS" >&2; exit 2; }
BASELINE=${BASELINE:-0}
PYTHON=${PYTHON:-$REPO/target/pyenv/bin/python}
[[ -x "$PYTHON" ]] || PYTHON=$(scripts/python-env.sh --tests-only)
"$PYTHON" -c 'import pymavlink' || { echo "$PYTHON has no pymavlink" >&2; exit 2; }
OUT=$(realpath -m "${OUT:-$REPO/out/ardupilot-sitl}")  # absolute: the runs work in other folders
IDENTIFY_FILE=${IDENTIFY_FILE-$OUT/identified-model.json}
DAEMON_ARGS=${DAEMON_ARGS-"--engage on-fault --models onnx/ardupilot_quadx"}
CONFIG=${CONFIG:-}
AIRFRAME=${AIRFRAME-$REPO/airframes/ardupilot_quadx.toml}
AUTOPILOT=${AUTOPILOT-ardupilot}
RETRIES=${RETRIES:-1}
POST_S=${POST_S:-12}
SEED=${SEED:-1}
HOVER_MIN=${HOVER_MIN:-5}
HOVER_MAX=${HOVER_MAX:-20}
GCS_PORT=14550 TAP_AP_PORT=14560 TAP_DAEMON_PORT=14561
mkdir -p "$OUT"

# Expand random:N into fail:MOTOR:HOVER_S runs (deterministic for a SEED).
RUNS=()
expanded=$("$PYTHON" "$REPO/scripts/expand-runs.py" "$SEED" "$HOVER_MIN" "$HOVER_MAX" "$@") # a bad random:N stops the script here
[[ -n $expanded ]] && mapfile -t RUNS <<<"$expanded"
[[ ${#RUNS[@]} -gt 0 ]] || RUNS=(healthy:30 fail:1:15 fail:2:15 fail:3:15 fail:4:15)

need_daemon=0
if [[ $BASELINE != 1 ]]; then
  for run in "${RUNS[@]}"; do [[ $run == bridge ]] || need_daemon=1; done
fi
if [[ $need_daemon == 1 ]]; then
  PROPGUARD=${PROPGUARD:-$REPO/target/release/propguard}
  [[ -x "$PROPGUARD" ]] || { echo "no daemon at $PROPGUARD: cargo build --release -p propguard (or BASELINE=1)" >&2; exit 2; }
  export ORT_DYLIB_PATH=${ORT_DYLIB_PATH:-$(scripts/ort-path.sh)}
fi
if [[ -z ${CRASH_CHECK:-} ]]; then
  if [[ $BASELINE == 1 ]]; then CRASH_CHECK=1; else CRASH_CHECK=0; fi
fi

TMP=$(mktemp -d)
PIDS=()
cleanup() {
  for p in "${PIDS[@]}"; do kill "$p" 2>/dev/null || true; done
  for p in "${PIDS[@]}"; do wait "$p" 2>/dev/null || true; done
  rm -rf "$TMP"
}
trap cleanup EXIT

runs_json=()
i=0
for run in "${RUNS[@]}"; do
  i=$((i + 1))
  IFS=: read -r kind a b <<<"$run"
  case $kind in
    healthy) motor=0; hover=${a:-30}; tag="$i-healthy" ;;
    fail) motor=${a:?fail:MOTOR}; hover=${b:-15}; tag="$i-fail$motor" ;;
    bridge) motor=0; hover=0; tag="$i-bridge" ;;
    *) echo "unknown run $run" >&2; exit 2 ;;
  esac
  attempt=0
  while :; do
  attempt=$((attempt + 1))
  # A fresh ArduPilot each run: its own working dir (no saved parameters,
  # eeprom.bin and logs stay there), the bridge in ./scripts.
  work="$TMP/ap-$i-$attempt"; rm -rf "$work"; mkdir -p "$work/scripts"
  cp "$REPO/ardupilot/propguard_bridge.lua" "$work/scripts/"
  cat >"$work/propguard.parm" <<EOF
FRAME_CLASS 1
FRAME_TYPE 1
SCR_ENABLE 1
SCR_VM_I_COUNT 100000
SERIAL1_PROTOCOL 2
SERIAL2_PROTOCOL -1
FS_CRASH_CHECK $CRASH_CHECK
EOF
  (cd "$work" && exec "$AP_BIN" --model x --speedup 1 -I0 \
      --defaults "$AP_DEFAULTS,$work/propguard.parm" \
      --serial0 "udpclient:127.0.0.1:$GCS_PORT" --serial1 "udpclient:127.0.0.1:$TAP_AP_PORT" \
      >"$OUT/$tag.ardupilot.log" 2>&1) &
  ap=$!; PIDS+=("$ap")
  ready="$work/tap-ready"
  "$PYTHON" "$REPO/scripts/ardupilot_mission.py" --kind "$kind" --motor "$motor" --hover "$hover" \
      --post "$POST_S" --gcs-port $GCS_PORT --tap-ap-port $TAP_AP_PORT --tap-daemon-port $TAP_DAEMON_PORT \
      --ready-file "$ready" >"$OUT/$tag.mission.json" 2>"$OUT/$tag.mission.log" &
  mission=$!; PIDS+=("$mission")
  dmn=
  if [[ $BASELINE != 1 && $kind != bridge ]]; then
    # The daemon asks for its streams when it starts: start it once the tap
    # relays to ArduPilot, or the requests are lost.
    for _ in $(seq 600); do [[ -e $ready ]] || ! kill -0 "$mission" 2>/dev/null && break; sleep 0.1; done
    dargs=(run --connect "udp:127.0.0.1:$TAP_DAEMON_PORT" --log-format json)
    [[ -n $CONFIG ]] && dargs+=(--config "$CONFIG")
    [[ -n $AIRFRAME ]] && dargs+=(--airframe "$AIRFRAME")
    [[ -n $AUTOPILOT ]] && dargs+=(--autopilot "$AUTOPILOT")
    [[ -n $IDENTIFY_FILE ]] && dargs+=(--identify-file "$IDENTIFY_FILE")
    # shellcheck disable=SC2086
    "$PROPGUARD" "${dargs[@]}" $DAEMON_ARGS >"$OUT/$tag.daemon.log" 2>&1 &
    dmn=$!; PIDS+=("$dmn")
  fi
  set +e
  wait "$mission"
  rc=$?
  set -e
  ap_alive=0; kill -0 "$ap" 2>/dev/null && ap_alive=1
  dmn_alive=1
  if [[ -n $dmn ]]; then
    kill -0 "$dmn" 2>/dev/null || dmn_alive=0
    kill "$dmn" 2>/dev/null || true; wait "$dmn" 2>/dev/null || true
  fi
  kill "$ap" 2>/dev/null || true; wait "$ap" 2>/dev/null || true
  # ArduPilot died (e.g. "Floating point exception" at boot, seen once in 11
  # boots) before the mission got anywhere: keep its log, run again.
  if [[ $rc != 0 && $ap_alive == 0 && $attempt -le $RETRIES ]]; then
    mv "$OUT/$tag.ardupilot.log" "$OUT/$tag.attempt$attempt.ardupilot.log"
    mv "$OUT/$tag.mission.log" "$OUT/$tag.attempt$attempt.mission.log"
    echo "run $run: ArduPilot exited during attempt $attempt, running it again" >&2
    continue
  fi
  break
  done
  "$PYTHON" - "$OUT/$tag.mission.json" "$OUT/$tag.daemon.log" "$rc" "$run" "$BASELINE" "$attempt" "$dmn_alive" <<'PY' | tee "$OUT/$tag.json"
import json, sys
mission, daemon_log, rc, run, baseline = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4], sys.argv[5] == "1"
attempts, daemon_alive = int(sys.argv[6]), sys.argv[7] == "1"
try:
    r = json.load(open(mission))
except Exception:
    r = {"error": "mission client failed", "rc": rc}
r["run"] = run
r["baseline"] = baseline
r["attempts"] = attempts
faults, other = [], []
try:
    for line in open(daemon_log, errors="replace"):
        try:
            e = json.loads(line)
        except ValueError:
            continue
        f = e.get("fields", {})
        if f.get("event") == "fault":
            faults.append({"t_s": f.get("t_s"), "motor": f.get("motor"), "p": f.get("probability"),
                           "daemon_latency_ms": f.get("latency_ms")})
        elif e.get("level") in ("WARN", "ERROR") and "running as root" not in f.get("message", ""):
            other.append(f.get("message"))
except FileNotFoundError:
    pass
if not baseline and r.get("kind") != "bridge":
    r["daemon_faults"] = faults
    r["daemon_warnings"] = sorted(set(m for m in other if m))[:10]
    if not daemon_alive:
        # it exited before the flight ended: say why (its last lines)
        tail = [l.strip() for l in open(daemon_log, errors="replace")][-3:]
        r["daemon_exited"] = tail
print(json.dumps(r))
PY
  runs_json+=("$OUT/$tag.json")
done

"$PYTHON" - "${runs_json[@]}" <<'PY'
import json, statistics, sys
rs = [json.load(open(p)) for p in sys.argv[1:]]
fails = [r for r in rs if r.get("kind") == "fail"]
tti = [r["time_to_impact_s"] for r in fails if r.get("time_to_impact_s") is not None]

def first_warning(r):
    w = [x for x in r.get("ardupilot_warnings", []) if x.get("after_fail_ms") is not None]
    return w[0] if w else None

fw = [first_warning(r) for r in fails]
bridge = [r for r in rs if r.get("kind") == "bridge"]
print(json.dumps({
    "runs": len(rs), "errors": sum(1 for r in rs if "error" in r),
    "healthy_hover_s": round(sum(r.get("healthy_hover_s", 0) for r in rs), 1),
    "false_alarms": sum(len(r.get("false_alarms", [])) for r in rs),
    "failures": len(fails),
    "crashed": sum(1 for r in fails if r.get("time_to_impact_s") is not None),
    "survived": sum(1 for r in fails if r.get("survived")),
    "time_to_impact_s": {"min": min(tti), "median": statistics.median(tti), "max": max(tti)} if tti else None,
    "detected": sum(1 for r in fails if r.get("detect_t_s") is not None),
    "correct_motor": sum(1 for r in fails if r.get("detect_correct_motor")),
    "detect_latency_ms": [r.get("detect_latency_ms") for r in fails],
    "ardupilot_first_warning_ms": [(w["after_fail_ms"], w["text"]) if w else None for w in fw],
    "bridge_pass": [r["bridge"]["pass"] for r in bridge if "bridge" in r],
}))
PY
