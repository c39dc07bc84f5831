"""Helpers for the MAVLink tests: a free UDP port, and the gimbal as a real process (the
HIL sim in --realtime, MAVLink on UDP loopback) that the tests start and stop."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest

from skyline_sim.hil import cli_run_command

REPO = Path(__file__).resolve().parents[2]
PEERS = Path(__file__).resolve().parent / "peers"


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def gimbal_process(tmp_path: Path, url: str, duration_s: float, *extra: str, scenario="gentle"):
    """`python -m firmware_app run --board sim --realtime --mavlink URL`; yields the Popen
    and the log path; SIGTERM on exit (the log is finalised)."""
    log = tmp_path / "gimbal.mcap"
    cmd = cli_run_command(
        scenario,
        "--no-camera",
        "--realtime",
        "--quiet",
        "--duration",
        str(duration_s),
        "--mavlink",
        url,
        "--log",
        str(log),
        *extra,
    )
    env = dict(os.environ, MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl")
    errf = open(tmp_path / "gimbal.stderr", "w")
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=errf)
    try:
        yield proc, log
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        errf.close()


def wait_for(pred, timeout_s: float, step_s: float = 0.05):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        v = pred()
        if v:
            return v
        time.sleep(step_s)
    return None


@pytest.fixture
def udp_port() -> int:
    return free_udp_port()
