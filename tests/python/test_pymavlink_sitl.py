"""propguard-sitl flown by a real ground-station library: pymavlink (pinned in
requirements.txt, MAVLink 2 via MAVLINK20=1).

Run:  scripts/python-env.sh --tests-only
      target/pyenv/bin/python -m pytest -q tests/python

The SITL binary is PROPGUARD_SITL_BIN when set, else target/debug/propguard-sitl
(built here with `cargo build -p propguard-sitl --bin propguard-sitl`); the
daemon's is PROPGUARD_BIN, else target/debug/propguard (its test also needs
ORT_DYLIB_PATH, and is skipped without it).
"""

import json
import os
import pathlib
import queue
import struct
import subprocess
import threading
import time

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported

import pytest  # noqa: E402
from pymavlink import mavutil  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[2]
mav = mavutil.mavlink


class Sitl:
    """One propguard-sitl process on a free loopback port."""

    def __init__(self, binary, *flags):
        self.proc = subprocess.Popen(
            [binary, "--listen", "udp:127.0.0.1:0", *flags],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.stderr = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()
        line = self.stderr.get(timeout=30)
        assert "listening udpin:" in line, line
        self.port = int(line.rsplit(":", 1)[1])
        # One more line per --also-listen.
        self.also_ports = [
            int(self.stderr.get(timeout=30).rsplit(":", 1)[1])
            for _ in range(list(flags).count("--also-listen"))
        ]

    def _pump(self):
        for line in self.proc.stderr:
            self.stderr.put(line.strip())

    def connect(self, port=None, **kw):
        m = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{port or self.port}", source_system=255, source_component=190, **kw
        )
        return m

    def finish(self, timeout=60):
        """Wait for the process; returns (exit code, JSON summary)."""
        out, _ = self.proc.communicate(timeout=timeout)
        return self.proc.returncode, json.loads(out.strip().splitlines()[-1])

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture
def start_sitl(sitl_bin):
    started = []

    def start(*flags):
        s = Sitl(sitl_bin, *flags)
        started.append(s)
        return s

    yield start
    for s in started:
        s.kill()


def hello(m):
    """A udpin SITL answers only after it has heard from us."""
    m.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    hb = m.wait_heartbeat(timeout=10)
    assert hb is not None, "no HEARTBEAT"
    return hb


def command(m, cmd, *params, timeout=10):
    p = list(params) + [0.0] * (7 - len(params))
    m.mav.command_long_send(1, 1, cmd, 0, *p)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=1)
        if ack is not None and ack.command == cmd:
            return ack.result
    return None


def wait(m, kind, pred=lambda msg: True, timeout=20):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = m.recv_match(type=kind, blocking=True, timeout=1)
        if msg is not None and pred(msg):
            return msg
    return None


def test_pymavlink_flies_measures_100hz_and_sees_the_crash(start_sitl):
    sitl = start_sitl("--speed", "4", "--allow-failure-injection", "--exit-on-crash", "--duration-s", "300")
    m = sitl.connect()
    hb = hello(m)
    assert hb.autopilot == mav.MAV_AUTOPILOT_PX4
    assert hb.type == mav.MAV_TYPE_QUADROTOR
    assert m.target_system == 1

    assert command(m, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    assert wait(m, "HEARTBEAT", lambda h: h.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED) is not None
    assert command(m, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0) == mav.MAV_RESULT_ACCEPTED
    assert wait(m, "LOCAL_POSITION_NED", lambda p: p.z < -4.7 and abs(p.vz) < 0.3, timeout=60) is not None

    # 100 Hz ATTITUDE_QUATERNION, measured on vehicle time.
    aq = mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
    assert command(m, mav.MAV_CMD_SET_MESSAGE_INTERVAL, aq, 10_000) == mav.MAV_RESULT_ACCEPTED
    stamps = []
    while not stamps or stamps[-1] - stamps[0] < 2000:
        msg = m.recv_match(type="ATTITUDE_QUATERNION", blocking=True, timeout=5)
        assert msg is not None, "ATTITUDE_QUATERNION stopped"
        stamps.append(msg.time_boot_ms)
    stamps = stamps[5:]  # the first few may still be at the old rate
    rate_hz = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1000.0)
    assert abs(rate_hz - 100.0) < 3.0, f"{rate_hz:.1f} Hz"
    steps = [b - a for a, b in zip(stamps, stamps[1:])]
    assert sum(1 for s in steps if s == 10) >= 0.95 * len(steps), steps

    # Motor 3 off: the built-in FC cannot hold it, the SITL reports the crash.
    result = command(
        m,
        mav.MAV_CMD_INJECT_FAILURE,
        mav.FAILURE_UNIT_SYSTEM_MOTOR,
        mav.FAILURE_TYPE_OFF,
        3,
    )
    assert result == mav.MAV_RESULT_ACCEPTED
    text = wait(m, "STATUSTEXT", lambda t: "Crashed at" in t.text, timeout=60)
    assert text is not None, "no crash STATUSTEXT"
    assert text.severity == mav.MAV_SEVERITY_CRITICAL
    landed = wait(m, "EXTENDED_SYS_STATE")
    assert landed.landed_state == mav.MAV_LANDED_STATE_ON_GROUND

    code, summary = sitl.finish()
    assert code == 3, "exit status 3 = crashed"
    assert summary["crashed"] is True
    assert summary["end"] == "crash"
    assert summary["health_mask"] == 0b1011


def test_refusals_parameters_and_a_clean_exit(start_sitl):
    sitl = start_sitl("--speed", "4", "--duration-s", "3")
    m = sitl.connect()
    hello(m)
    failure = (mav.FAILURE_UNIT_SYSTEM_MOTOR, mav.FAILURE_TYPE_OFF, 1)
    assert command(m, mav.MAV_CMD_INJECT_FAILURE, *failure) == mav.MAV_RESULT_DENIED
    m.mav.param_request_read_send(1, 1, b"SYS_AUTOSTART", -1)
    p = wait(m, "PARAM_VALUE", lambda v: v.param_id == "SYS_AUTOSTART")
    assert p is not None and p.param_type == mav.MAV_PARAM_TYPE_INT32
    # INT32 parameters are encoded bytewise, like PX4's.
    assert struct.unpack("<i", struct.pack("<f", p.param_value))[0] == 4001
    m.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 4.0, mav.MAV_PARAM_TYPE_REAL32)
    p = wait(m, "PARAM_VALUE", lambda v: v.param_id == "MIS_TAKEOFF_ALT")
    assert p is not None and p.param_value == 4.0
    m.mav.mission_request_list_send(1, 1)
    assert wait(m, "MISSION_COUNT").count == 0
    code, summary = sitl.finish()
    assert code == 0
    assert summary["crashed"] is False and summary["end"] == "duration"
    assert summary["health_mask"] == 0b1111


def test_signing_with_pymavlink(start_sitl, tmp_path):
    key = bytes(range(32))
    keyfile = tmp_path / "key.hex"
    keyfile.write_text(key.hex() + "\n")
    sitl = start_sitl("--speed", "4", "--signing-key", str(keyfile))

    unsigned = sitl.connect()
    unsigned.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    assert command(unsigned, mav.MAV_CMD_REQUEST_MESSAGE, 148, timeout=2) is None, "unsigned command answered"
    unsigned.close()

    signed = sitl.connect()
    signed.setup_signing(key, sign_outgoing=True)
    hb = hello(signed)
    assert hb.get_signed(), "the SITL signs what it sends"
    assert command(signed, mav.MAV_CMD_REQUEST_MESSAGE, 148) == mav.MAV_RESULT_ACCEPTED
    assert wait(signed, "AUTOPILOT_VERSION") is not None


def test_bad_flags_are_refused_with_the_flag_named(sitl_bin):
    r = subprocess.run([sitl_bin, "--airframe", "no-such-frame"], capture_output=True, text=True, timeout=30)
    assert r.returncode != 0
    assert "--airframe" in r.stderr


def test_signed_exchange_between_pymavlink_and_the_daemon(daemon_bin, tmp_path):
    """pymavlink plays a signing autopilot: it checks the daemon's signatures
    (an unsigned or wrongly signed packet would be dropped by pymavlink), and
    the daemon's own count says it took pymavlink's signed packets and ignored
    the unsigned ones."""
    if not os.environ.get("ORT_DYLIB_PATH"):
        pytest.skip("ORT_DYLIB_PATH is unset (the daemon loads its models first)")
    key = bytes(range(100, 132))
    keyfile = tmp_path / "key.hex"
    keyfile.write_text(key.hex() + "\n")
    keyfile.chmod(0o600)
    ap = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=1, source_component=1)
    port = ap.port.getsockname()[1]
    ap.setup_signing(key, sign_outgoing=True)
    proc = subprocess.Popen(
        [
            daemon_bin, "run", "--connect", f"udp:127.0.0.1:{port}", "--models", str(ROOT / "onnx"),
            "--signing-key", str(keyfile), "--log-format", "json",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        hb = ap.recv_match(type="HEARTBEAT", blocking=True, timeout=30)
        assert hb is not None, "no (validly signed) HEARTBEAT from the daemon"
        assert hb.get_signed(), "the daemon's HEARTBEAT is not signed"
        assert hb.get_srcComponent() == 191 and hb.type == mav.MAV_TYPE_ONBOARD_CONTROLLER
        # Signed autopilot traffic, then unsigned packets from the same socket.
        for _ in range(20):
            ap.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0, mav.MAV_STATE_STANDBY)
            time.sleep(0.01)
        ap.mav.signing.sign_outgoing = False
        for _ in range(7):
            ap.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0, mav.MAV_STATE_STANDBY)
        # The daemon's stream requests arrive signed too.
        req = wait(ap, "COMMAND_LONG", lambda c: c.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL, timeout=10)
        assert req is not None and req.get_signed()
        time.sleep(0.3)
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
    stopped = [json.loads(line) for line in err.splitlines() if '"propguard stopped"' in line]
    assert stopped, err[-2000:]
    fields = stopped[-1]["fields"]
    assert fields["accepted"] >= 20, fields
    assert fields["unsigned"] == 7, fields
    assert fields["bad_signature"] == 0, fields


def test_a_ground_station_sees_the_daemon_name_the_lost_motor(sitl_bin, daemon_bin, tmp_path):
    """The whole system from a pymavlink ground station on its own SITL port
    (like QGroundControl on 14550 beside the companion on 14540): it arms,
    takes off, the SITL loses motor 2 at t = 12 s, and the daemon's
    STATUSTEXT naming M2 reaches the ground station (the SITL forwards a
    companion's STATUSTEXT, as PX4 does); the vehicle survives."""
    if not os.environ.get("ORT_DYLIB_PATH"):
        pytest.skip("ORT_DYLIB_PATH is unset (the daemon loads its models first)")
    sitl = Sitl(
        sitl_bin, "--also-listen", "udp:127.0.0.1:0", "--speed", "4", "--lockstep-ms", "200",
        "--fail", "t=12,motor=2", "--duration-s", "25", "--exit-on-crash",
    )
    config = tmp_path / "propguard.toml"
    config.write_text(
        f'[link]\nconnect = "udp:127.0.0.1:{sitl.port}"\nreclaim_after_ms = 3\n'
        f'[models]\ndir = "{ROOT / "onnx"}"\n[log]\nformat = "json"\n'
        # The daemon here is an unoptimized debug build flying a 4x SITL: the
        # in-flight identification (247 candidate fits a tick) made it miss
        # its ticks and the vehicle crash. It is measured in release instead
        # (propguard bench, tests/identify_sitl.rs).
        "[identify]\nenabled = false\n"
    )
    daemon = subprocess.Popen(
        [daemon_bin, "run", "--config", str(config)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    try:
        time.sleep(0.5)
        m = sitl.connect(port=sitl.also_ports[0])
        hello(m)
        assert command(m, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
        assert command(m, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0) == mav.MAV_RESULT_ACCEPTED
        texts = []

        def seen(t):
            texts.append((t.get_srcComponent(), t.text))
            return "PropGuard" in t.text and "M2 lost" in t.text

        named = wait(m, "STATUSTEXT", seen, timeout=60)
        assert named is not None, f"no PropGuard STATUSTEXT naming M2; saw {texts}"
        assert named.get_srcComponent() == 191, "forwarded under the daemon's own component id"
        code, summary = sitl.finish(timeout=60)
    finally:
        daemon.terminate()
        daemon.communicate(timeout=20)
    assert code == 0 and not summary["crashed"], summary
    assert summary["overrides"]["accepted"] > 100, summary
