"""`propguard replay` on real PX4 flight logs, checked against pyulog (the
PX4 project's own ULog reader, pinned in requirements.txt): every topic the
replay reads has as many samples as pyulog finds, and a log with streams too
slow for the detector is said to be one.

The daemon's binary is PROPGUARD_BIN, else target/debug/propguard (built
here); the replay loads the models, so it needs ORT_DYLIB_PATH (skipped
without it).
"""

import json
import os
import pathlib
import subprocess

import pytest
from pyulog import ULog

ROOT = pathlib.Path(__file__).resolve().parents[2]
LOGS = ROOT / "tests" / "data" / "px4"
TOPICS = [
    "vehicle_attitude",
    "vehicle_angular_velocity",
    "vehicle_local_position",
    "actuator_outputs",
    "vehicle_status",
    "vehicle_land_detected",
]


@pytest.fixture(scope="module")
def propguard(daemon_bin):
    if not os.environ.get("ORT_DYLIB_PATH"):
        pytest.skip("ORT_DYLIB_PATH is unset (export ORT_DYLIB_PATH=$(scripts/ort-path.sh))")
    return daemon_bin


def pyulog_counts(path):
    log = ULog(str(path), message_name_filter_list=TOPICS)
    counts = {}
    first_rates = None
    for d in log.data_list:
        if d.multi_id == 0:
            counts[d.name] = len(d.data["timestamp"])
            if d.name == "vehicle_angular_velocity":
                first_rates = d.data["timestamp"][0]
    if first_rates is not None and "vehicle_attitude" in counts:
        # The replay pairs an attitude with the latest body rates: one
        # logged before the first rates has none and is not a sample.
        att = log.get_dataset("vehicle_attitude").data["timestamp"]
        counts["vehicle_attitude"] = int((att >= first_rates).sum())
    return counts


@pytest.mark.parametrize("name", ["sample_log_small.ulg", "sample_appended_multiple.ulg"])
def test_replay_reads_what_pyulog_reads(propguard, name):
    path = LOGS / name
    out = subprocess.run(
        [propguard, "replay", str(path)], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    summary = json.loads(lines[-2])
    assert summary["ulog"]["topics"] == pyulog_counts(path)
    assert summary["ulog"]["truncated"] is False
    # Motor outputs at 10 Hz: too slow for the residual detector, and said so.
    assert summary["rates_enough"] is False
    assert "below the 100 Hz the detector needs" in lines[-1]
    assert summary["verdicts"] == 0, lines


def test_a_broken_ulog_is_a_clear_error(propguard, tmp_path):
    bad = tmp_path / "broken.ulg"
    bad.write_bytes(b"ULog\x01\x12\x35\x01" + b"\x00" * 4)
    out = subprocess.run([propguard, "replay", str(bad)], capture_output=True, text=True, timeout=60)
    assert out.returncode != 0
    assert "not a ULog" in out.stderr
    assert "panicked" not in out.stderr
