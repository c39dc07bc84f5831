"""Issue 7 durability: SIGKILL at random moments loses at most 0.2 s of flight log;
SIGTERM and Ctrl-C finalise the log, turn the servos' torque off and exit 0."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import time

import pytest

from firmware_app.flightlog import read_log
from skyline_sim.hil import cli_run_command

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _start(log, *extra):
    cmd = cli_run_command(
        "hover",
        "--no-camera",
        "--realtime",
        "--quiet",
        "--duration",
        "120",
        "--log",
        str(log),
        *extra,
    )
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    return subprocess.Popen(
        cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _wait_for_loop(proc, log, timeout_s=60.0):
    """Until the log holds a /loop/clock record (the loop runs and has flushed once)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if proc.poll() is not None:
            raise AssertionError(f"the run ended early: {proc.stderr.read()}")
        if log.exists() and log.stat().st_size > 0 and read_log(log).topic("/loop/clock"):
            return
        time.sleep(0.05)
    raise AssertionError("the loop did not start")


def test_sigkill_at_20_random_moments_loses_at_most_0_2_s(tmp_path):
    rng = random.Random(7)
    losses = []
    for i in range(20):
        log = tmp_path / f"kill{i}.mcap"
        proc = _start(log)
        try:
            _wait_for_loop(proc, log)
            time.sleep(rng.uniform(0.05, 1.5))
            kill_mono_ns = time.monotonic_ns()  # CLOCK_MONOTONIC, as the child's pacer
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.stdout.close()
            proc.stderr.close()
        res = read_log(log)
        assert res.problem is not None or not res.complete  # a killed log has no footer
        clocks = res.topic("/loop/clock")
        assert clocks, res.summary()
        c = clocks[-1].data
        # the paced loop's sim time at the kill (an over-estimate if the loop lagged)
        t_kill = c["t_ns"] + (kill_mono_ns - c["monotonic_ns"])
        last = max(m.log_time_ns for m in res.messages)
        losses.append((t_kill - last) * 1e-9)
    losses.sort()
    print(f"SIGKILL x20: log lost median {losses[10]:.3f} s, max {losses[-1]:.3f} s")
    assert losses[-1] <= 0.2, losses


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_and_ctrl_c_finalise_the_log_and_turn_torque_off(tmp_path, sig):
    log = tmp_path / "t.mcap"
    proc = _start(log)
    try:
        _wait_for_loop(proc, log)
        time.sleep(0.3)
        proc.send_signal(sig)
        rc = proc.wait(timeout=30)
        err = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
        proc.stderr.close()
    assert rc == 0, err
    assert "stopped by a signal" in err
    res = read_log(log)
    assert res.complete and res.problem is None, res.summary()
    texts = [m.data["text"] for m in res.topic("/status/text")]
    assert "servos: torque off (shutdown)" in texts
    assert res.topic("/loop/stats")
