#!/usr/bin/env bash
# PropGuard against PX4 SITL with the SIH simulator (quadrotor X).
#
# PX4 >= 1.14 takes no actuator override from a companion over MAVLink (its
# direct motor control is the DDS bridge). Without AGENT the daemon detects
# and alerts only (--engage never, no motor command sent); with AGENT it
# takes the motors over through the Micro XRCE-DDS Agent (docs/px4.md). It
# reads PX4's ACTUATOR_OUTPUT_STATUS in PWM (units told apart by range) and
# names a motor PX4 reports stopped (below PWM min).
#
# Usage:
#   PX4_DIR=/path/to/PX4-Autopilot scripts/px4-sitl.sh [RUN ...]
#     RUN = healthy[:HOVER_S]           take off to 5 m, hover, land by disarm
#         | fail:MOTOR[:HOVER_S]        take off, hover, MAV_CMD_INJECT_FAILURE motor off
#         | random:N                    N failures at random motors after a random
#                                       hover (HOVER_MIN..HOVER_MAX s, 5..20), from SEED (1)
#     default: healthy:60 fail:1:20 fail:2:20 fail:3:20 fail:4:20
# Needs: a built PX4 ($PX4_DIR/build/px4_sitl_default/bin/px4, see
# ../shared/REAL-AUTOPILOTS.md), the release daemon (PROPGUARD, default
# target/release/propguard), Python with pymavlink (PYTHON, default
# target/pyenv/bin/python from scripts/python-env.sh) and ONNX Runtime
# (ORT_DYLIB_PATH, default scripts/ort-path.sh).
# Prints one JSON line per run and a summary JSON line last; OUT (default
# out/px4-sitl) keeps every run's PX4 console, daemon log and JSON.
# IDENTIFY_FILE (default $OUT/identified-model.json; empty: none) is the
# daemon's identified residual model, kept across the runs like on one
# vehicle: delete it to start from the airframe's nominal model.
#
# Wiring (the daemon, the tap and the mission on loopback; PX4 SITL itself
# binds its MAVLink ports 14580, 18570, 14280, 13030 and 19450 on every
# interface, and the Agent its UDP 8888: run it on a machine whose network
# you trust, or firewall those ports):
#   PX4 onboard link  udp 14580 (listens) -> 14540  <-> tap (this script's
#   Python, counts what PX4 streams)  127.0.0.1:14541 <-> daemon
#   (--connect udp:127.0.0.1:14541); PX4 latches onto the first peer that
#   sends to 14580, so the daemon can also connect to 14580 directly.
#   PX4 ground link   udp 18570 (listens) -> 14550  <-> mission client
#   (pymavlink udpin:127.0.0.1:14550): params, arm, take-off, failure injection.
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$(pwd)

: "${PX4_DIR:?set PX4_DIR to a PX4 source tree with build/px4_sitl_default built}"
PX4_BUILD="$PX4_DIR/build/px4_sitl_default"
[[ -x "$PX4_BUILD/bin/px4" ]] || { echo "no $PX4_BUILD/bin/px4: build PX4 SITL first" >&2; exit 2; }
PROPGUARD=${PROPGUARD:-$REPO/target/release/propguard}
[[ -x "$PROPGUARD" ]] || { echo "no daemon at $PROPGUARD: cargo build --release -p propguard" >&2; exit 2; }
PYTHON=${PYTHON:-$REPO/target/pyenv/bin/python}
[[ -x "$PYTHON" ]] || PYTHON=$(scripts/python-env.sh --tests-only)
"$PYTHON" -c 'import pymavlink' || { echo "$PYTHON has no pymavlink" >&2; exit 2; }
export ORT_DYLIB_PATH=${ORT_DYLIB_PATH:-$(scripts/ort-path.sh)}
OUT=${OUT:-$REPO/out/px4-sitl}
AIRFRAME=${AIRFRAME:-$REPO/airframes/px4_sih_quadx.toml}
DAEMON_ARGS=${DAEMON_ARGS:-}
# AGENT (a MicroXRCEAgent binary): the takeover. The agent runs beside PX4
# (UDP 8888), the daemon publishes on PX4's DDS bridge (a build with
# --features px4-dds) and engages on a fault with CONTROLLER (default
# model-based: no policy is trained for this vehicle yet). KILL_DAEMON_S:
# kill -9 the daemon that many seconds after the loss (PX4's offboard-loss
# failsafe then takes over; the report says after how long).
AGENT=${AGENT:-}
CONTROLLER=${CONTROLLER:-model-based}
ENGAGE_ARGS=(--engage never)
if [[ -n $AGENT ]]; then
  [[ -x $AGENT ]] || { echo "AGENT=$AGENT is not an executable MicroXRCEAgent" >&2; exit 2; }
  ENGAGE_ARGS=(--engage on-fault --px4-bridge dds --controller "$CONTROLLER")
  POST_S=${POST_S:-10}
fi
POST_S=${POST_S:-4}
mkdir -p "$OUT"
IDENTIFY_FILE=${IDENTIFY_FILE-$OUT/identified-model.json}
IDENTIFY_ARGS=()
[[ -n $IDENTIFY_FILE ]] && IDENTIFY_ARGS=(--identify-file "$IDENTIFY_FILE")
SEED=${SEED:-1} HOVER_MIN=${HOVER_MIN:-5} HOVER_MAX=${HOVER_MAX:-20}
# Expand random:N into fail:MOTOR:HOVER_S runs (deterministic for a SEED).
RUNS=()
expanded=$("$PYTHON" "$REPO/scripts/expand-runs.py" "$SEED" "$HOVER_MIN" "$HOVER_MAX" "$@") # a bad random:N stops the script here
[[ -n $expanded ]] && mapfile -t RUNS <<<"$expanded"
[[ ${#RUNS[@]} -gt 0 ]] || RUNS=(healthy:60 fail:1:20 fail:2:20 fail:3:20 fail:4:20)

TMP=$(mktemp -d)
PIDS=()
cleanup() {
  for p in "${PIDS[@]}"; do kill "$p" 2>/dev/null || true; done
  for p in "${PIDS[@]}"; do wait "$p" 2>/dev/null || true; done
  rm -rf "$TMP"
}
trap cleanup EXIT


# The mission client, the onboard-link tap and the report.
cat > "$TMP/mission.py" <<'PY'
import json, math, os, socket, struct, sys, threading, time, lzma, glob
os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

kind, motor, hover_s, tap_port, daemon_port, events_json = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]), sys.argv[6]
post_s = float(sys.argv[7])
t_wall0 = time.time()
def log(*a):
    print(f"[{time.time() - t_wall0:6.1f}s]", *a, file=sys.stderr, flush=True)

# PX4 event names (libevents metadata of the build), id -> name.
event_names = {}
for f in glob.glob(events_json):
    try:
        data = json.load(lzma.open(f) if f.endswith(".xz") else open(f))
        for comp, c in data.get("components", {}).items():
            for g in c.get("event_groups", {}).values():
                for sub, e in g.get("events", {}).items():
                    event_names[(int(comp) << 24) | int(sub)] = e.get("name", "?")
                    event_names[int(sub)] = e.get("name", "?")
    except Exception as e:
        log("events metadata:", f, e)

# --- tap: PX4 onboard link <-> daemon, counting what PX4 streams ---------------
class Tap(threading.Thread):
    def __init__(self):
        super().__init__(daemon=True)
        self.px4 = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.px4.bind(("127.0.0.1", tap_port))          # PX4 sends here (14540)
        self.px4_addr = ("127.0.0.1", 14580)             # and listens here
        self.dmn = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.dmn.bind(("127.0.0.1", daemon_port))        # the daemon connects here
        self.dmn_addr = None
        self.parser = mavlink2.MAVLink(None); self.parser.robust_parsing = True
        self.dparser = mavlink2.MAVLink(None); self.dparser.robust_parsing = True
        self.lock = threading.Lock()
        self.counts = {}          # msg name -> list of wall times
        self.outputs = []         # (t_s vehicle, [4 outputs]) from ACTUATOR_OUTPUT_STATUS
        self.servo = []           # (t_s, [4 pwm]) from SERVO_OUTPUT_RAW
        self.pos = []             # (t_s, z, vz)
        self.att = []             # (t_s, roll, pitch, p, q, r)
        self.daemon_sent = {}
        self.daemon_text = []
        self.events = []
        self.stop = False
    def run(self):
        import select
        while not self.stop:
            r, _, _ = select.select([self.px4, self.dmn], [], [], 0.1)
            for s in r:
                data, addr = s.recvfrom(65536)
                if s is self.px4:
                    if self.dmn_addr: self.dmn.sendto(data, self.dmn_addr)
                    self.count(data)
                else:
                    self.dmn_addr = addr
                    self.px4.sendto(data, self.px4_addr)
                    try:
                        for m in self.dparser.parse_buffer(data) or []:
                            n = m.get_type()
                            with self.lock:
                                self.daemon_sent[n] = self.daemon_sent.get(n, 0) + 1
                                if n == "STATUSTEXT": self.daemon_text.append((time.time(), m.text))
                    except Exception: pass
    def count(self, data):
        try: msgs = self.parser.parse_buffer(data) or []
        except Exception: return
        now = time.time()
        with self.lock:
            for m in msgs:
                n = m.get_type()
                if m.get_srcSystem() != 1 or m.get_srcComponent() != 1: continue
                self.counts.setdefault(n, []).append(now)
                if n == "ACTUATOR_OUTPUT_STATUS": self.outputs.append((m.time_usec / 1e6, list(m.actuator[:4]), m.active))
                elif n == "SERVO_OUTPUT_RAW": self.servo.append((m.time_usec / 1e6, [m.servo1_raw, m.servo2_raw, m.servo3_raw, m.servo4_raw]))
                elif n == "LOCAL_POSITION_NED": self.pos.append((m.time_boot_ms / 1e3, m.z, m.vz, m.x, m.y))
                elif n == "ATTITUDE_QUATERNION":
                    w, x, y, z = m.q1, m.q2, m.q3, m.q4
                    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
                    pitch = math.asin(max(-1, min(1, 2 * (w * y - z * x))))
                    self.att.append((m.time_boot_ms / 1e3, roll, pitch, m.rollspeed, m.pitchspeed, m.yawspeed))
                elif n == "EVENT": self.events.append(("onboard", m.event_time_boot_ms / 1e3, m.id))
    def rates(self, t0, t1):
        with self.lock:
            return {n: round(sum(1 for t in ts if t0 <= t < t1) / (t1 - t0), 1) for n, ts in sorted(self.counts.items())}

tap = Tap(); tap.start()

# --- mission client on the ground link ---------------------------------------
gcs = mavutil.mavlink_connection("udpin:127.0.0.1:14550", source_system=255, source_component=190)
gcs.wait_heartbeat(timeout=60)
log("ground link up")
gcs_events = []
state = {"armed": False, "z": None, "t_boot": 0.0, "texts": []}
def pump(timeout=0.05):
    end = time.time() + timeout
    while True:
        m = gcs.recv_match(blocking=True, timeout=max(0.0, end - time.time()))
        if m is None: return
        n = m.get_type()
        if m.get_srcSystem() != 1: continue
        if n == "HEARTBEAT" and m.get_srcComponent() == 1:
            state["armed"] = bool(m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        elif n == "LOCAL_POSITION_NED": state["z"] = m.z; state["t_boot"] = m.time_boot_ms / 1e3
        elif n == "EVENT": gcs_events.append(("ground", m.event_time_boot_ms / 1e3, m.id))
        elif n == "STATUSTEXT": state["texts"].append((state["t_boot"], m.text)); log("STATUSTEXT", m.text)
        if time.time() >= end: return

def set_param(name, value, int32=True):
    v = struct.unpack("<f", struct.pack("<i", value))[0] if int32 else float(value)
    t = mavutil.mavlink.MAV_PARAM_TYPE_INT32 if int32 else mavutil.mavlink.MAV_PARAM_TYPE_REAL32
    for _ in range(10):
        gcs.mav.param_set_send(1, 1, name.encode(), v, t)
        end = time.time() + 1.0
        while time.time() < end:
            m = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
            if m and m.param_id == name:
                got = struct.unpack("<i", struct.pack("<f", m.param_value))[0] if int32 else m.param_value
                if (got == value) if int32 else abs(got - value) < 1e-4:
                    log("param", name, "=", got); return
    raise SystemExit(f"could not set {name}")

def command(cmd, *p, wait=True):
    p = list(p) + [0] * (7 - len(p))
    gcs.mav.command_long_send(1, 1, cmd, 0, *p)
    if not wait: return None
    end = time.time() + 2
    while time.time() < end:
        m = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
        if m and m.command == cmd: return m.result
    return None

for mid in (mavutil.mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavutil.mavlink.MAVLINK_MSG_ID_HEARTBEAT):
    command(mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 1e5 if mid != 0 else 1e6)
set_param("SYS_FAILURE_EN", 1)
set_param("CA_FAILURE_MODE", 1)
set_param("MIS_TAKEOFF_ALT", 5.0, int32=False)

# Arm (retry until the estimator is ready) and take off.
t_arm = None
for attempt in range(60):
    r = command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    pump(0.5)
    if r == 0 or state["armed"]:
        t_arm = time.time(); break
    time.sleep(1.5)
if t_arm is None: raise SystemExit("PX4 never armed")
log("armed")
r = command(mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"), float("nan"), float("nan"))
log("takeoff ack", r)
end = time.time() + 40
while time.time() < end:
    pump(0.2)
    if state["z"] is not None and state["z"] < -4.7: break
else: raise SystemExit(f"take-off did not reach 4.7 m (z={state['z']})")
pump(3.0)          # settle into the hold
t_hover0_wall = time.time(); t_hover0 = state["t_boot"]
log(f"hovering at z={state['z']:.2f} from t={t_hover0:.2f}")
while time.time() - t_hover0_wall < hover_s: pump(0.2)
t_hover1_wall = time.time(); t_hover1 = state["t_boot"]

result = {"kind": kind, "hover_start_t_s": t_hover0, "hover_end_t_s": t_hover1,
          "healthy_hover_s": round(t_hover1 - t_hover0, 2),
          "onboard_link_rates_hz_during_hover": tap.rates(t_hover0_wall, t_hover1_wall)}
inject_t = None
if kind == "fail":
    inject_t = state["t_boot"]
    r = command(mavutil.mavlink.MAV_CMD_INJECT_FAILURE, mavutil.mavlink.FAILURE_UNIT_SYSTEM_MOTOR,
                mavutil.mavlink.FAILURE_TYPE_OFF, motor, wait=True)
    log("inject ack", r)
    result.update(motor=motor, inject_ack=r, inject_sent_t_s=inject_t)
    kill_s = float(os.environ.get("KILL_DAEMON_S") or "nan")
    end = time.time() + post_s
    while time.time() < end:
        pump(0.2)
        if math.isfinite(kill_s) and time.time() >= end - post_s + kill_s and "daemon_killed_t_s" not in result:
            os.kill(int(os.environ["DAEMON_PID"]), 9)   # the daemon dies while engaged
            result["daemon_killed_t_s"] = state["t_boot"]
            log("daemon killed")
else:
    command(mavutil.mavlink.MAV_CMD_NAV_LAND, wait=True)
    end = time.time() + 12
    while time.time() < end and (state["z"] is None or state["z"] < -0.3): pump(0.2)
    pump(2)
tap.stop = True
with tap.lock:
    outputs, servo, pos, att = list(tap.outputs), list(tap.servo), list(tap.pos), list(tap.att)
    result["daemon_sent_to_px4"] = dict(tap.daemon_sent)
    result["daemon_statustext"] = [t for _, t in tap.daemon_text]
hover_out = [o for t, o, _ in outputs if t_hover0 <= t <= t_hover1]
if hover_out:
    result["hover_outputs_mean"] = [round(sum(o[i] for o in hover_out) / len(hover_out), 1) for i in range(4)]
    result["actuator_output_status_active"] = outputs[-1][2]
hover_att = [a for a in att if t_hover0 <= a[0] <= t_hover1]
if hover_att:
    result["hover_peak_rate_rad_s"] = round(max(max(abs(a[3]), abs(a[4]), abs(a[5])) for a in hover_att), 3)
if kind == "fail":
    # Onset: the first motor output PX4 reports with the failed motor below idle.
    onset = next((t for t, o, _ in outputs if t >= inject_t - 0.5 and o[motor - 1] < 950), None)
    onset_servo = next((t for t, o in servo if t >= inject_t - 0.5 and o[motor - 1] < 950), None)
    result["onset_t_s"] = onset if onset is not None else onset_servo
    if result["onset_t_s"] is not None:
        t0 = result["onset_t_s"]
        post = [a for a in att if t0 <= a[0] <= t0 + 0.5]
        if post:
            result["peak_roll_pitch_deg_0_5s"] = round(math.degrees(max(max(abs(a[1]), abs(a[2])) for a in post)), 1)
            result["peak_rate_deg_s_0_5s"] = round(math.degrees(max(max(abs(a[3]), abs(a[4])) for a in post)), 1)
        ground = next((t for t, z, vz, _, _ in pos if t > t0 and z > -0.15), None)
        result["ground_t_s"] = ground
        result["time_to_ground_s"] = round(ground - t0, 3) if ground else None
        result["survived"] = ground is None
        hold = [p for p in pos if t_hover0 <= p[0] <= inject_t]
        if hold and ground is None:
            hx, hy, hz = (sum(p[i] for p in hold) / len(hold) for i in (3, 4, 1))
            after = [p for p in pos if p[0] >= t0 + 2.0]
            if after:
                result["max_error_after_recovery_m"] = round(max(math.dist((p[3], p[4], p[1]), (hx, hy, hz)) for p in after), 2)
evs = {}
for link, t, i in tap.events + gcs_events:
    evs.setdefault((t, i), {"t_s": t, "id": i, "name": event_names.get(i, event_names.get(i & 0xFFFFFF, None)), "links": []})["links"].append(link)
result["px4_events"] = sorted(evs.values(), key=lambda e: e["t_s"])
result["px4_statustext"] = state["texts"]
json.dump(result, sys.stdout)
PY

runs_json=()
i=0
for run in "${RUNS[@]}"; do
  i=$((i + 1))
  IFS=: read -r kind a b <<<"$run"
  case $kind in
    healthy) motor=0; hover=${a:-60} ;;
    fail) motor=${a:?fail:MOTOR}; hover=${b:-20} ;;
    *) echo "unknown run $run" >&2; exit 2 ;;
  esac
  tag="$i-$kind${motor/#0/}"
  [[ $kind == fail ]] && tag="$i-fail$motor"
  # A fresh PX4 each run: its own working copy of the rootfs, no saved parameters.
  work="$TMP/px4-$i"; mkdir -p "$work"
  if [[ -n $AGENT ]]; then
    LD_LIBRARY_PATH="$(dirname "$AGENT")/../lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}" \
      "$AGENT" udp4 -p 8888 >"$OUT/$tag.agent.log" 2>&1 &
    agent=$!; PIDS+=("$agent")
  fi
  (cd "$work" && PX4_SIM_MODEL=sihsim_quadx PX4_SIMULATOR=sihsim exec "$PX4_BUILD/bin/px4" -d \
      -w "$work" "$PX4_BUILD/etc" >"$OUT/$tag.px4.log" 2>&1) &
  px4=$!; PIDS+=("$px4")
  sleep 3
  "$PROPGUARD" run --connect udp:127.0.0.1:14541 "${ENGAGE_ARGS[@]}" --airframe "$AIRFRAME" \
      --log-format json "${IDENTIFY_ARGS[@]}" $DAEMON_ARGS >"$OUT/$tag.daemon.log" 2>&1 &
  dmn=$!; PIDS+=("$dmn")
  set +e
  DAEMON_PID=$dmn "$PYTHON" "$TMP/mission.py" "$kind" "$motor" "$hover" 14540 14541 \
      "$PX4_BUILD/events/*.json*" "$POST_S" >"$OUT/$tag.mission.json" 2>"$OUT/$tag.mission.log"
  rc=$?
  set -e
  kill "$dmn" "$px4" ${agent:-} 2>/dev/null || true
  wait "$dmn" 2>/dev/null || true; wait "$px4" 2>/dev/null || true
  [[ -n ${agent:-} ]] && { wait "$agent" 2>/dev/null || true; }
  ulg=$(find "$work" -name '*.ulg' -printf '%T@ %p\n' 2>/dev/null | sort -n | tail -1 | cut -d' ' -f2-)
  [[ -n $ulg ]] && cp "$ulg" "$OUT/$tag.ulg"
  "$PYTHON" - "$OUT/$tag.mission.json" "$OUT/$tag.daemon.log" "$rc" "$run" "$OUT/$tag.ulg" <<'PY' | tee "$OUT/$tag.json"
import json, os, sys
mission, daemon_log, rc, run, ulg = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4], sys.argv[5]
try: r = json.load(open(mission))
except Exception: r = {"error": "mission client failed", "rc": rc}
r["run"] = run
faults, other = [], []
for line in open(daemon_log, errors="replace"):
    try: e = json.loads(line)
    except ValueError: continue
    f = e.get("fields", {})
    if f.get("event") == "fault":
        faults.append({"t_s": f.get("t_s"), "motor": f.get("motor"), "p": f.get("probability"), "daemon_latency_ms": f.get("latency_ms")})
    elif e.get("level") in ("WARN", "ERROR") and "running as root" not in f.get("message", ""):
        other.append(f.get("message"))
r["daemon_faults"] = faults
r["daemon_warnings"] = sorted(set(m for m in other if m))[:10]
if "hover_start_t_s" in r:
    t0, t1 = r["hover_start_t_s"], r.get("inject_sent_t_s") or r["hover_end_t_s"]
    r["false_alarms"] = [f for f in faults if f["t_s"] is not None and f["t_s"] < (r.get("onset_t_s") or t1)]
    if r.get("kind") == "fail" and r.get("onset_t_s") is not None:
        after = [f for f in faults if f["t_s"] is not None and f["t_s"] >= r["onset_t_s"]]
        if after:
            r["detect_t_s"] = after[0]["t_s"]; r["detect_motor"] = after[0]["motor"]
            r["detect_latency_ms"] = round((after[0]["t_s"] - r["onset_t_s"]) * 1e3, 1)
            r["detect_correct_motor"] = after[0]["motor"] == r.get("motor")
        else:
            r["detect_t_s"] = None
        fd = [e for e in r.get("px4_events", []) if e["t_s"] >= r["onset_t_s"] and e.get("name") and "failure_detector" in e["name"]]
        r["px4_failure_detector"] = ({"name": fd[0]["name"], "latency_ms": round((fd[0]["t_s"] - r["onset_t_s"]) * 1e3, 1)} if fd else None)
        # The takeover in PX4's own log: when it entered offboard (nav_state 14)
        # after the daemon named the fault.
        if r.get("detect_t_s") is not None and os.path.exists(ulg):
            try:
                from pyulog import ULog
                st = ULog(ulg, ["vehicle_status"]).get_dataset("vehicle_status").data
                t_off = next((t / 1e6 for t, n in zip(st["timestamp"], st["nav_state"]) if n == 14 and t / 1e6 >= r["onset_t_s"]), None)
                r["px4_offboard_t_s"] = t_off
                r["takeover_latency_ms"] = round((t_off - r["detect_t_s"]) * 1e3, 1) if t_off is not None else None
                if r.get("daemon_killed_t_s") is not None:
                    # PX4's offboard-loss failsafe: when it left offboard after the daemon died.
                    k = r["daemon_killed_t_s"]
                    t_left = next((t / 1e6 for t, n in zip(st["timestamp"], st["nav_state"]) if n != 14 and t / 1e6 >= k), None)
                    r["px4_left_offboard_t_s"] = t_left
                    r["offboard_loss_failsafe_s"] = round(t_left - k, 3) if t_left is not None else None
            except Exception as e:
                r["ulog_error"] = str(e)
print(json.dumps(r))
PY
  runs_json+=("$OUT/$tag.json")
done

"$PYTHON" - "${runs_json[@]}" <<'PY'
import json, sys
rs = [json.load(open(p)) for p in sys.argv[1:]]
hover = sum(r.get("healthy_hover_s", 0) for r in rs)
fa = sum(len(r.get("false_alarms", [])) for r in rs)
fails = [r for r in rs if r.get("kind") == "fail"]
print(json.dumps({
    "runs": len(rs), "healthy_hover_s": round(hover, 1), "false_alarms": fa,
    "failures": len(fails),
    "detected": sum(1 for r in fails if r.get("detect_t_s") is not None),
    "correct_motor": sum(1 for r in fails if r.get("detect_correct_motor")),
    "latencies_ms": [r.get("detect_latency_ms") for r in fails],
    "px4_failure_detector_ms": [(r.get("px4_failure_detector") or {}).get("latency_ms") for r in fails],
}))
PY
