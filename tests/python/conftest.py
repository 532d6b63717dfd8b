"""Fixtures shared by the tests against real peers."""

import os
import pathlib
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def daemon_bin():
    """The propguard binary: PROPGUARD_BIN when set, else built here (debug)."""
    path = os.environ.get("PROPGUARD_BIN")
    if path:
        return path
    subprocess.run(
        ["cargo", "build", "--quiet", "-p", "propguard", "--bin", "propguard"],
        cwd=ROOT,
        check=True,
    )
    return str(ROOT / "target" / "debug" / "propguard")
