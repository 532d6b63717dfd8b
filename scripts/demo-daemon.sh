#!/usr/bin/env bash
# The full-system demo: propguard-sitl (a PX4-like autopilot on MAVLink), the
# propguard daemon next to it, and a pymavlink mission client that arms, takes
# off to 5 m and fails motor 1 at t = 10 s (MAV_CMD_INJECT_FAILURE). The
# daemon detects the loss and flies the 3-motor policy. Prints a short story
# (fault time, detection latency, error after recovery, survived).
#
#   scripts/demo-daemon.sh                 # 5x real time, motor 1
#   SPEED=1 MOTOR=3 scripts/demo-daemon.sh # real time, motor 3
#   DOUBLE=1 scripts/demo-daemon.sh        # and the opposing motor 5 s later (two-motor policy)
#   NO_DAEMON=1 scripts/demo-daemon.sh     # the same flight without PropGuard (crashes)
#   AIRFRAME=airframes/ardupilot_quadx.toml MODELS=onnx/ardupilot_quadx scripts/demo-daemon.sh
#                                          # another vehicle and its policies
#   VEHICLE=FILE.toml NOISE=1 scripts/demo-daemon.sh
#                                          # the SITL flies FILE (the daemon still believes
#                                          # AIRFRAME) in sensor noise and 2 m/s gusts
# FAIL_AT (s, default 10), DOUBLE_AFTER (s, default 5), SEED, OUT (folder), PLOT=0.
#
# Files: out/demo-daemon/{truth.csv,flight.png,sitl.json,daemon.log,record.mcap,record.png}
# (record.mcap: the daemon's record, opens in Foxglove).
set -euo pipefail
cd "$(dirname "$0")/.."
SPEED=${SPEED:-5}
# Once the daemon has the motors, the SITL waits up to this long (wall ms) for
# its answer to each attitude, so a busy machine cannot make it late (0 = off).
LOCKSTEP_MS=${LOCKSTEP_MS:-200}
MOTOR=${MOTOR:-1}
AIRFRAME=${AIRFRAME:-paper}
VEHICLE=${VEHICLE:-$AIRFRAME}
FAIL_AT=${FAIL_AT:-10}
DOUBLE_AFTER=${DOUBLE_AFTER:-5}
SEED=${SEED:-1}
disturbances=()
if [[ -n "${NOISE:-}" ]]; then disturbances=(--noise --wind default); fi
MODELS=${MODELS:-onnx}
DURATION=${DURATION:-30}
PORT=${PORT:-14540}
GCS_PORT=${GCS_PORT:-14550}
out=${OUT:-out/demo-daemon}
mkdir -p "$out"

cargo build --release -p propguard-sitl --bin propguard-sitl -p propguard --bin propguard \
  -p propguard-train --bin propguard-train >&2
py=$(scripts/python-env.sh --tests-only)
export ORT_DYLIB_PATH=${ORT_DYLIB_PATH:-$(scripts/ort-path.sh)}

cat > "$out/propguard.toml" <<EOF
airframe = "$AIRFRAME"
[link]
connect = "udp:127.0.0.1:$PORT"
# The SITL (like PX4's UDP server mode) streams to whoever spoke last: take it back fast.
reclaim_after_ms = 3
[models]
dir = "$MODELS"
[log]
format = "json"
record = "$out/record.mcap"
EOF

pids=()
cleanup() { for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done; }
trap cleanup EXIT

target/release/propguard-sitl --airframe "$VEHICLE" --seed "$SEED" "${disturbances[@]}" --listen "udp:127.0.0.1:$PORT" --also-listen "udp:127.0.0.1:$GCS_PORT" --speed "$SPEED" --lockstep-ms "$LOCKSTEP_MS" \
  --allow-failure-injection --log "$out/truth.csv" --duration-s "$DURATION" --exit-on-crash \
  > "$out/sitl.json" 2> "$out/sitl.log" &
sitl=$!
pids+=("$sitl")
sleep 0.5
if [[ -z "${NO_DAEMON:-}" ]]; then
  target/release/propguard run --config "$out/propguard.toml" 2> "$out/daemon.log" &
  pids+=("$!")
  sleep 1
fi

# The ground station has its own link (like PX4: 14540 offboard, 14550 GCS).
MAVLINK20=1 "$py" - "$GCS_PORT" "$MOTOR" "$SPEED" "${DOUBLE:-}" "$FAIL_AT" "$DOUBLE_AFTER" <<'PY'
import sys, time
from pymavlink import mavutil
port, motor, speed, double = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), bool(sys.argv[4])
fail_at, double_after = float(sys.argv[5]), float(sys.argv[6])
m = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)

def say():
    m.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)

def command(cmd, *p):
    p = list(p) + [0.0] * (7 - len(p))
    for _ in range(5):
        m.mav.command_long_send(1, 1, cmd, 0, *p)
        ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
        if ack is not None and ack.command == cmd:
            return ack.result
    return None

def vehicle():
    """(vehicle time s, altitude m): speak, then read (the SITL answers its last peer)."""
    while m.recv_match(blocking=False) is not None:
        pass
    say()
    pos = m.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=1.0)
    return (pos.time_boot_ms / 1e3, -pos.z) if pos else None

say()
assert command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0, "arm refused"
assert command(mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0) == 0, "takeoff refused"
print("mission: armed, taking off to 5 m", file=sys.stderr)
silent = 0
while True:
    time.sleep(0.2 / speed)
    v = vehicle()
    silent = 0 if v else silent + 1
    if silent >= 10:
        sys.exit("mission: the vehicle stopped answering before the failure")
    if v and v[0] >= fail_at and v[1] > 4.5:
        break
def fail(k):
    m.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_INJECT_FAILURE, 0,
                            mavutil.mavlink.FAILURE_UNIT_SYSTEM_MOTOR, mavutil.mavlink.FAILURE_TYPE_OFF,
                            k, 0, 0, 0, 0)

fail(motor)
print(f"mission: motor {motor} failed at t = {v[0]:.2f} s", file=sys.stderr)
if double:
    first, silent = v[0], 0
    while True:
        time.sleep(0.2 / speed)
        v = vehicle()
        silent = 0 if v else silent + 1
        if silent >= 3:
            # The SITL has stopped (the vehicle crashed, --exit-on-crash).
            print("mission: the vehicle no longer answers; no second failure", file=sys.stderr)
            sys.exit(0)
        if v and v[0] >= first + double_after:
            break
    opposite = {1: 2, 2: 1, 3: 4, 4: 3}[motor]
    fail(opposite)
    print(f"mission: motor {opposite} failed at t = {v[0]:.2f} s", file=sys.stderr)
PY

wait "$sitl" || true
pids=("${pids[@]:1}")
cleanup
sleep 0.2

"$py" - "$out" <<'PY'
import csv, json, math, sys
out = sys.argv[1]
rows = list(csv.DictReader(open(f"{out}/truth.csv")))
summary = json.loads(open(f"{out}/sitl.json").read().strip().splitlines()[-1])
# Every motor lost (truth: the health mask), and every fault PropGuard named.
losses, mask = [], 15
for r in rows:
    h = int(r["health_mask"])
    for k in range(4):
        if mask & ~h & (1 << k):
            losses.append((float(r["t_s"]), k + 1))
    mask &= h
detections = []
try:
    for line in open(f"{out}/daemon.log"):
        try:
            e = json.loads(line)
        except ValueError:
            continue
        f = e.get("fields", {})
        if f.get("event") == "fault":
            detections.append((f["t_s"], f["motor"], f["probability"]))
except FileNotFoundError:
    pass
fault = losses[0][0] if losses else None
end = float(rows[-1]["t_s"])
errs = [math.dist((float(r["x_m"]), float(r["y_m"]), float(r["z_m"])), (0, 0, -5))
        for r in rows if fault is not None and float(r["t_s"]) >= losses[-1][0] + 2.0]
if not losses:
    print("no failure happened")
latencies = []
for t, k in losses:
    print(f"motor {k} failed at t = {t:.2f} s")
    d = next((d for d in detections if d[1] == k and d[0] >= t), None)
    if d:
        latencies.append(d[0] - t)
        print(f"PropGuard detected M{k} at t = {d[0]:.2f} s "
              f"(latency {1e3 * (d[0] - t):.0f} ms, p = {d[2]:.2f}) and took over")
    else:
        print(f"PropGuard did not name M{k}")
if errs:
    print(f"position error from 2 s after the last failure to t = {end:.1f} s: max {max(errs):.2f} m, "
          f"final {errs[-1]:.2f} m")
print("SURVIVED" if not summary["crashed"] else f"CRASHED at t = {summary['crash']['t_s']:.2f} s")
print(json.dumps({"faults": [{"t_s": t, "motor": k} for t, k in losses],
                  "detections": [{"t_s": d[0], "motor": d[1], "probability": d[2]} for d in detections],
                  "fault_t_s": fault, "latency_s": latencies[0] if latencies else None,
                  "latencies_s": latencies,
                  "max_error_after_m": max(errs) if errs else None, "survived": not summary["crashed"]}))
PY
if [[ "${PLOT:-1}" != 0 ]]; then
  target/release/propguard-train flight-plot --truth "$out/truth.csv" --out "$out/flight.png" >&2 \
    || echo "no plot (see above); the numbers stand" >&2
  target/release/propguard-train flight-plot --record "$out/record.mcap" --threshold 40 --out "$out/record.png" >&2 \
    || echo "no record plot (see above)" >&2
fi
