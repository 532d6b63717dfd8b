#!/usr/bin/env python3
"""One ArduCopter SITL flight for scripts/ardupilot-sitl.sh; prints one JSON object.

Kinds:
  healthy  GUIDED, arm, take off to ALT, hover HOVER_S, report.
  fail     the same, then a hidden motor failure (SIM_ENGINE_MUL=0,
           SIM_ENGINE_FAIL=bit of the motor's servo output): SITL's physics
           loses that motor's thrust while ArduPilot's outputs (and
           SERVO_OUTPUT_RAW) still command it. Watch POST_S seconds.
  bridge   no flight: arm on the ground and act as the daemon, sending
           SET_ACTUATOR_CONTROL_TARGET to ardupilot/propguard_bridge.lua over
           the companion link; check SERVO_OUTPUT_RAW follows it, that bad
           messages are ignored, and that the outputs lapse back to
           ArduPilot's after PGB_TIMEOUT_MS.

Links (all loopback; ArduPilot's serial ports are `udpclient`, so ArduPilot
sends first and we learn its ephemeral port):
  ground   ArduPilot SERIAL0 -> 127.0.0.1:GCS_PORT, this client (udpin).
  onboard  ArduPilot SERIAL1 -> 127.0.0.1:TAP_AP_PORT <- tap (this client,
           counts and timestamps) -> 127.0.0.1:TAP_DAEMON_PORT <- the
           daemon (`--connect udp:127.0.0.1:TAP_DAEMON_PORT`).
"""
import argparse
import json
import math
import os
import re
import select
import socket
import sys
import threading
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mav2  # noqa: E402

P = argparse.ArgumentParser()
P.add_argument("--kind", choices=["healthy", "fail", "bridge"], required=True)
P.add_argument("--motor", type=int, default=0)
P.add_argument("--hover", type=float, default=20.0)
P.add_argument("--alt", type=float, default=10.0)
P.add_argument("--post", type=float, default=12.0, help="seconds watched after the failure")
P.add_argument("--survive-after", type=float, default=10.0)
P.add_argument("--recovery-s", type=float, default=2.0, help="position error counted from this long after the failure")
P.add_argument("--gcs-port", type=int, default=14550)
P.add_argument("--tap-ap-port", type=int, default=14560)
P.add_argument("--tap-daemon-port", type=int, default=14561)
P.add_argument("--boot-timeout", type=float, default=240.0)
P.add_argument("--bridge-timeout-ms", type=int, default=100)
P.add_argument("--ready-file", help="created once the tap relays to ArduPilot (then start the daemon)")
A = P.parse_args()

T0 = time.time()
AP_SYS, AP_COMP = 1, 1


def log(*a):
    print(f"[{time.time() - T0:6.1f}s]", *a, file=sys.stderr, flush=True)


class Clock:
    """Vehicle time (s since ArduPilot boot) from the newest ATTITUDE; SITL runs at speedup 1."""

    def __init__(self):
        self.lock = threading.Lock()
        self.t_boot = None
        self.wall = None

    def update(self, t_boot):
        with self.lock:
            self.t_boot, self.wall = t_boot, time.time()

    def at(self, wall):
        with self.lock:
            if self.t_boot is None:
                return None
            return round(self.t_boot + (wall - self.wall), 4)

    def now(self):
        return self.at(time.time())


clock = Clock()


class Tap(threading.Thread):
    """ArduPilot's onboard link <-> the daemon; counts and timestamps both ways."""

    def __init__(self):
        super().__init__(daemon=True)
        self.ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.ap.bind(("127.0.0.1", A.tap_ap_port))
        self.dmn = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.dmn.bind(("127.0.0.1", A.tap_daemon_port))
        self.ap_addr = None
        self.dmn_addr = None
        self.ap_parser = mav2.MAVLink(None)
        self.ap_parser.robust_parsing = True
        self.dmn_parser = mav2.MAVLink(None)
        self.dmn_parser.robust_parsing = True
        self.lock = threading.Lock()
        self.from_ap = {}        # name -> count
        self.from_daemon = {}    # name -> count
        self.daemon_text = []    # (vehicle t, text)
        self.daemon_actuator = []  # (vehicle t, controls[:4])
        self.stop = False

    def run(self):
        while not self.stop:
            r, _, _ = select.select([self.ap, self.dmn], [], [], 0.1)
            for s in r:
                try:
                    data, addr = s.recvfrom(65536)
                except OSError:
                    continue
                now = time.time()
                if s is self.ap:
                    if self.ap_addr is None and A.ready_file:
                        open(A.ready_file, "w").close()
                    self.ap_addr = addr
                    if self.dmn_addr:
                        self.dmn.sendto(data, self.dmn_addr)
                    self._count(self.ap_parser, data, self.from_ap, None)
                else:
                    self.dmn_addr = addr
                    if self.ap_addr:
                        self.ap.sendto(data, self.ap_addr)
                    self._count(self.dmn_parser, data, self.from_daemon, now)

    def _count(self, parser, data, counts, wall):
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:
            return
        with self.lock:
            for m in msgs:
                n = m.get_type()
                counts[n] = counts.get(n, 0) + 1
                if wall is None:
                    continue
                if n == "STATUSTEXT":
                    self.daemon_text.append((clock.at(wall), m.text))
                elif n == "SET_ACTUATOR_CONTROL_TARGET":
                    self.daemon_actuator.append((clock.at(wall), [round(c, 1) for c in m.controls[:4]]))

    def send_to_ap(self, buf):
        """Send as if from the daemon's port (bridge test)."""
        if self.ap_addr:
            self.ap.sendto(buf, self.ap_addr)


tap = Tap()
tap.start()

gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{A.gcs_port}", source_system=255, source_component=190)
st = {"armed": False, "mode": None, "att": [], "pos": [], "servo": [], "texts": [], "named": {},
      "params": {}, "ekf_flags": 0, "gps_fix": 0, "home_z": None}


def handle(m):
    n = m.get_type()
    if n == "BAD_DATA":
        return
    src, comp = m.get_srcSystem(), m.get_srcComponent()
    if n == "STATUSTEXT":
        t = clock.now()
        st["texts"].append({"t_s": t, "src": f"{src}/{comp}", "severity": m.severity, "text": m.text})
        log("STATUSTEXT", f"{src}/{comp}", m.severity, m.text)
        return
    if src != AP_SYS or comp != AP_COMP:
        return
    if n == "HEARTBEAT":
        st["armed"] = bool(m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        st["mode"] = m.custom_mode
    elif n == "ATTITUDE":
        t = m.time_boot_ms / 1e3
        clock.update(t)
        st["att"].append((t, m.roll, m.pitch, m.rollspeed, m.pitchspeed, m.yawspeed))
    elif n == "LOCAL_POSITION_NED":
        st["pos"].append((m.time_boot_ms / 1e3, m.x, m.y, m.z))
    elif n == "SERVO_OUTPUT_RAW":
        st["servo"].append((m.time_usec / 1e6, [m.servo1_raw, m.servo2_raw, m.servo3_raw, m.servo4_raw]))
    elif n == "PARAM_VALUE":
        st["params"][m.param_id] = m.param_value
    elif n == "NAMED_VALUE_FLOAT":
        st["named"][m.name] = m.value
    elif n == "POSITION_TARGET_LOCAL_NED":
        st["target"] = (round(m.x, 2), round(m.y, 2), round(m.z, 2), m.type_mask)
    elif n == "EKF_STATUS_REPORT":
        st["ekf_flags"] = m.flags
    elif n == "GPS_RAW_INT":
        st["gps_fix"] = m.fix_type


def pump(timeout=0.05):
    end = time.time() + timeout
    while True:
        m = gcs.recv_match(blocking=True, timeout=max(0.0, end - time.time()))
        if m is not None:
            handle(m)
        if time.time() >= end:
            return


def wait_until(cond, timeout, what):
    end = time.time() + timeout
    while time.time() < end:
        pump(0.1)
        if cond():
            return
    raise SystemExit(f"timed out waiting for {what}")


def command(cmd, *p, timeout=2.0):
    p = list(p) + [0] * (7 - len(p))
    gcs.mav.command_long_send(AP_SYS, AP_COMP, cmd, 0, *p)
    end = time.time() + timeout
    while time.time() < end:
        m = gcs.recv_match(blocking=True, timeout=0.1)
        if m is None:
            continue
        handle(m)
        if m.get_type() == "COMMAND_ACK" and m.command == cmd:
            return m.result
    return None


def set_param(name, value, ptype=mavutil.mavlink.MAV_PARAM_TYPE_REAL32):
    """ArduPilot encodes every parameter value as a float cast (C_CAST), also integers."""
    for _ in range(10):
        t_send = clock.now()
        st["params"].pop(name, None)
        gcs.mav.param_set_send(AP_SYS, AP_COMP, name.encode(), float(value), ptype)
        end = time.time() + 1.0
        while time.time() < end:
            m = gcs.recv_match(blocking=True, timeout=0.05)
            if m is None:
                continue
            handle(m)
            if m.get_type() == "PARAM_VALUE" and m.param_id == name and abs(m.param_value - value) < 1e-4:
                return t_send, clock.now()
    raise SystemExit(f"could not set {name}={value}")


def get_param(name):
    for _ in range(10):
        st["params"].pop(name, None)
        gcs.mav.param_request_read_send(AP_SYS, AP_COMP, name.encode(), -1)
        end = time.time() + 1.0
        while time.time() < end:
            pump(0.05)
            if name in st["params"]:
                return st["params"][name]
    raise SystemExit(f"could not read {name}")


def interval(msg_id, hz):
    return command(mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)


# --- boot ---------------------------------------------------------------------
gcs.wait_heartbeat(timeout=60)
log("ground link up")
M = mavutil.mavlink
for mid, hz in ((M.MAVLINK_MSG_ID_ATTITUDE, 100), (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50),
                (M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, 100 if A.kind == "bridge" else 50),
                (M.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 2), (M.MAVLINK_MSG_ID_GPS_RAW_INT, 2)):
    interval(mid, hz)
wait_until(lambda: clock.t_boot is not None, 20, "ATTITUDE")
servo_of_motor = {}
for n in range(1, 9):
    f = int(get_param(f"SERVO{n}_FUNCTION"))
    if 33 <= f <= 36:
        servo_of_motor[f - 32] = n
log("motor -> servo output", servo_of_motor)
result = {"kind": A.kind, "servo_of_motor": servo_of_motor}
for p in ("FRAME_CLASS", "FRAME_TYPE", "SCR_ENABLE", "FS_CRASH_CHECK"):
    result[p] = get_param(p)

# GUIDED, then arm as soon as ArduPilot's pre-arm checks (EKF using GPS) pass.
GUIDED = 4
end = time.time() + A.boot_timeout
while time.time() < end:
    command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
    r = command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    pump(0.3)
    if st["armed"]:
        break
    pump(2.0)
else:
    raise SystemExit("ArduPilot never armed")
t_arm = clock.now()
log(f"armed at t={t_arm:.2f} (gps fix {st['gps_fix']}, ekf flags {st['ekf_flags']:#x})")
result["armed_t_s"] = t_arm


def finish():
    tap.stop = True
    with tap.lock:
        result["onboard_link_from_ardupilot"] = dict(tap.from_ap)
        result["onboard_link_from_daemon"] = dict(tap.from_daemon)
    json.dump(result, sys.stdout)
    print()
    sys.exit(0)


# --- bridge test: act as the daemon on the onboard link --------------------------
if A.kind == "bridge":
    wait_until(lambda: tap.ap_addr is not None, 10, "ArduPilot on the onboard link")
    sender = mav2.MAVLink(None, srcSystem=1, srcComponent=191)
    sender.robust_parsing = True

    def send(controls, sysid=1, compid=191, target=(1, 1), group=0):
        sender.srcSystem, sender.srcComponent = sysid, compid
        msg = mav2.MAVLink_set_actuator_control_target_message(
            int((clock.now() or 0) * 1e6), group, target[0], target[1], list(controls) + [0.0] * 4)
        tap.send_to_ap(msg.pack(sender))

    def outputs_between(t0, t1):
        return [o for t, o in st["servo"] if t0 <= t <= t1]

    def run_for(seconds, controls=None, **kw):
        end = time.time() + seconds
        while time.time() < end:
            if controls is not None:
                send(controls, **kw)
            pump(0.01)

    checks = {}
    pump(1.0)
    t = clock.now()
    before = outputs_between(t - 0.8, t)
    checks["armed_idle_outputs"] = before[-1] if before else None
    ours = [1150, 1160, 1170, 1180]
    # Bad messages first: none may move the outputs.
    bad = {
        "nan": ([1150, float("nan"), 1170, 1180], {}),
        "inf": ([1150, 1160, float("inf"), 1180], {}),
        "below_800": ([799, 1160, 1170, 1180], {}),
        "above_2200": ([1150, 1160, 1170, 2201], {}),
        "motor4_zero": ([1150, 1160, 1170, 0], {}),
        "wrong_sender_comp": (ours, {"compid": 190}),
        "wrong_sender_sys": (ours, {"sysid": 7}),
        "wrong_target_comp": (ours, {"target": (1, 0)}),
        "group_1": (ours, {"group": 1}),
    }
    ignored = {}
    for name, (ctl, kw) in bad.items():
        t0 = clock.now()
        run_for(0.3, ctl, **kw)
        seen = outputs_between(t0, clock.now())
        ignored[name] = bool(seen) and all(o != ours for o in seen)
    checks["bad_messages_ignored"] = ignored
    pump(0.5)
    rej = st["named"].get("PGB_REJ")
    # Good messages at 50 Hz for 2 s.
    t_first_send = clock.now()
    end = time.time() + 2.0
    while time.time() < end:
        send(ours)
        pump(0.02)
    t_last_send = clock.now()
    seen = [(t, o) for t, o in st["servo"] if t_first_send <= t <= t_last_send]
    first = next((t for t, o in seen if o == ours), None)
    checks["override_latency_ms"] = round((first - t_first_send) * 1e3, 1) if first else None
    checks["override_share"] = round(sum(1 for t, o in seen if first and t >= first and o == ours)
                                     / max(1, sum(1 for t, o in seen if first and t >= first)), 3)
    # Stop sending: the outputs must go back to ArduPilot's within the timeout.
    pump(1.0)
    after = [(t, o) for t, o in st["servo"] if t > t_last_send]
    back = next((t for t, o in after if o != ours), None)
    checks["lapse_after_last_send_ms"] = round((back - t_last_send) * 1e3, 1) if back else None
    checks["outputs_after_lapse"] = after[-1][1] if after else None
    pump(1.5)  # PGB_ counters are sent at most once a second
    checks["pgb_ok"] = st["named"].get("PGB_OK")
    checks["pgb_rej"] = st["named"].get("PGB_REJ")
    checks["pgb_rej_before_good"] = rej
    checks["bridge_texts"] = [x for x in st["texts"] if "PropGuard bridge" in x["text"]]
    timeout = A.bridge_timeout_ms
    checks["pass"] = bool(
        all(ignored.values()) and first is not None and checks["override_share"] >= 0.95
        and back is not None and checks["lapse_after_last_send_ms"] <= timeout + 60
        and checks["outputs_after_lapse"] != ours
        and any("override on" in x["text"] for x in checks["bridge_texts"])
        and any("lapsed" in x["text"] for x in checks["bridge_texts"]))
    result["bridge"] = checks
    command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)
    finish()

# --- take-off and hover ----------------------------------------------------------
r = command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, A.alt)
log("takeoff ack", r)
wait_until(lambda: st["pos"] and -st["pos"][-1][3] > A.alt - 0.3, 60, f"take-off to {A.alt} m")
# Hold here with an explicit GUIDED position target: in its TakeOff submode
# ArduPilot reports POSITION_TARGET_LOCAL_NED as (0, 0, 0), the ground,
# which is what a companion holding "the autopilot's target" would fly to.
_, x0, y0, _ = st["pos"][-1]
hold = (round(x0, 2), round(y0, 2), -A.alt)
gcs.mav.set_position_target_local_ned_send(
    0, AP_SYS, AP_COMP, M.MAV_FRAME_LOCAL_NED, 0b0000_1111_1111_1000, *hold, 0, 0, 0, 0, 0, 0, 0, 0)
result["hold_target_ned_m"] = list(hold)
interval(M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, 10)
pump(3.0)
t_hover0 = clock.now()
log(f"hovering at {-st['pos'][-1][3]:.2f} m from t={t_hover0:.2f}")
end = time.time() + A.hover
while time.time() < end:
    pump(0.2)
t_hover1 = clock.now()
result["ardupilot_target_ned_m"] = st.get("target")
result.update(hover_start_t_s=t_hover0, hover_end_t_s=t_hover1, healthy_hover_s=round(t_hover1 - t_hover0, 2))
ref_pts = [p for p in st["pos"] if t_hover1 - 1.0 <= p[0] <= t_hover1]
ref = [sum(p[i] for p in ref_pts) / len(ref_pts) for i in (1, 2, 3)]
hover_pts = [p for p in st["pos"] if t_hover0 <= p[0] <= t_hover1]
result["hover_max_pos_err_m"] = round(max(math.dist(p[1:], ref) for p in hover_pts), 3) if hover_pts else None

t_fail = None
if A.kind == "fail":
    servo = servo_of_motor.get(A.motor)
    if servo is None:
        raise SystemExit(f"no servo output has Motor{A.motor}")
    set_param("SIM_ENGINE_MUL", 0.0)
    t_send, t_ack = set_param("SIM_ENGINE_FAIL", 1 << (servo - 1), M.MAV_PARAM_TYPE_INT32)
    t_fail = t_send
    log(f"motor {A.motor} (servo {servo}) failed at t={t_fail:.3f} (ack {1e3 * (t_ack - t_send):.0f} ms later)")
    result.update(motor=A.motor, engine_fail_mask=1 << (servo - 1), fail_t_s=t_fail,
                  fail_ack_ms=round(1e3 * (t_ack - t_send), 1))
    end = time.time() + A.post
    while time.time() < end:
        pump(0.2)
else:
    pump(1.0)
t_end = clock.now()

# --- report ------------------------------------------------------------------------
texts = st["texts"]
with tap.lock:
    daemon_text = list(tap.daemon_text)
    daemon_act = list(tap.daemon_actuator)
t_ref = t_fail if t_fail is not None else t_hover1


def rel(t):
    return None if t is None else round((t - t_ref) * 1e3, 1)


ap_all = [x for x in texts if x["src"] == f"{AP_SYS}/{AP_COMP}"]
# the bridge's own texts come from the autopilot too: reported apart
result["bridge_texts"] = [dict(x, after_fail_ms=rel(x["t_s"])) for x in ap_all
                          if x["text"].startswith("PropGuard bridge") and x["t_s"] is not None and x["t_s"] >= t_ref]
ap_texts = [x for x in ap_all if not x["text"].startswith("PropGuard bridge")]
result["ardupilot_warnings"] = [dict(x, after_fail_ms=rel(x["t_s"])) for x in ap_texts
                                if x["t_s"] is not None and x["t_s"] >= t_ref and x["severity"] <= 4]
result["ardupilot_texts_after"] = [dict(x, after_fail_ms=rel(x["t_s"])) for x in ap_texts
                                   if x["t_s"] is not None and x["t_s"] >= t_ref and x["severity"] > 4]
# PropGuard's own STATUSTEXT, seen on the onboard link (and, forwarded by ArduPilot, on the ground link).
if not daemon_text:
    daemon_text = [(x["t_s"], x["text"]) for x in texts if x["src"].endswith("/191")]
lost = [(t, s) for t, s in daemon_text if "lost" in s]
result["daemon_statustext"] = [{"t_s": t, "text": s} for t, s in daemon_text][:20]
result["daemon_actuator_msgs"] = len(daemon_act)
result["daemon_first_actuator_t_s"] = daemon_act[0][0] if daemon_act else None
result["false_alarms"] = [{"t_s": t, "text": s} for t, s in lost if t is not None and t < t_ref]
if A.kind == "fail":
    after = [(t, s) for t, s in lost if t is not None and t >= t_fail]
    if after:
        t, s = after[0]
        mm = re.search(r"M(\d)", s)
        result.update(detect_t_s=t, detect_text=s, detect_latency_ms=rel(t),
                      detect_motor=int(mm.group(1)) if mm else None,
                      detect_correct_motor=bool(mm and int(mm.group(1)) == A.motor))
    else:
        result["detect_t_s"] = None
    engaged = [(t, s) for t, s in daemon_text if t is not None and t >= t_fail and "flying" in s]
    result["daemon_engaged_after_fail_ms"] = rel(engaged[0][0]) if engaged else None
    takeover = [x for x in ap_all if "override on" in x["text"] and x["t_s"] is not None and x["t_s"] >= t_fail]
    result["bridge_override_after_fail_ms"] = rel(takeover[0]["t_s"]) if takeover else None
    post_att = [a for a in st["att"] if t_fail <= a[0] <= t_fail + 0.5]
    if post_att:
        result["peak_roll_pitch_deg_0_5s"] = round(math.degrees(max(max(abs(a[1]), abs(a[2])) for a in post_att)), 1)
        result["peak_rate_deg_s_0_5s"] = round(math.degrees(max(max(abs(a[3]), abs(a[4])) for a in post_att)), 1)
    hit = next((x for x in ap_texts if x["text"].startswith("SIM Hit ground") and x["t_s"] and x["t_s"] >= t_fail), None)
    low = next((p for p in st["pos"] if p[0] >= t_fail and -p[3] < 0.5), None)
    # Impact: SITL's own ground contact ("SIM Hit ground at V m/s"), else the
    # first LOCAL_POSITION_NED below 0.5 m.
    impact_t = hit["t_s"] if hit else (low[0] if low else None)
    result["below_0_5m_after_fail_s"] = round(low[0] - t_fail, 3) if low else None
    result["sim_hit_ground"] = hit["text"] if hit else None
    m_speed = re.search(r"([-0-9.]+) m/s", hit["text"]) if hit else None
    result["impact_speed_m_s"] = round(abs(float(m_speed.group(1))), 2) if m_speed else None
    result["impact_t_s"] = impact_t
    result["time_to_impact_s"] = round(impact_t - t_fail, 3) if impact_t else None
    alive_pts = [p for p in st["pos"] if p[0] >= t_fail + A.survive_after]
    result["survived"] = impact_t is None and bool(alive_pts) and all(-p[3] >= 0.5 for p in alive_pts)
    post = [p for p in st["pos"] if p[0] >= t_fail]
    rec = [p for p in post if p[0] >= t_fail + A.recovery_s]
    result["max_pos_err_m"] = round(max(math.dist(p[1:], ref) for p in post), 2) if post else None
    result["max_pos_err_after_recovery_m"] = (round(max(math.dist(p[1:], ref) for p in rec), 2)
                                              if rec and result["survived"] else None)
    result["min_alt_m"] = round(min(-p[3] for p in post), 2) if post else None
result["end_t_s"] = t_end
finish()
