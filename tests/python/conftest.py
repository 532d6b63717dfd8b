"""Fixtures shared by the tests against real peers."""

import os
import pathlib
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


def cargo_bin(package, env_var):
    """The binary `package` of this workspace: `env_var` when set, else built here (debug)."""
    path = os.environ.get(env_var)
    if path:
        return path
    subprocess.run(["cargo", "build", "--quiet", "-p", package, "--bin", package], cwd=ROOT, check=True)
    return str(ROOT / "target" / "debug" / package)


@pytest.fixture(scope="session")
def daemon_bin():
    """The propguard binary: PROPGUARD_BIN when set, else built here."""
    return cargo_bin("propguard", "PROPGUARD_BIN")


@pytest.fixture(scope="session")
def sitl_bin():
    """The propguard-sitl binary: PROPGUARD_SITL_BIN when set, else built here."""
    return cargo_bin("propguard-sitl", "PROPGUARD_SITL_BIN")
