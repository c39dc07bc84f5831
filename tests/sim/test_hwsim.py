"""`--board hwsim`: the hardware board's wall-clock loop and real drivers on emulated
devices behind real ptys, driven by a physics process (skyline_sim/hwsim.py)."""

from __future__ import annotations

import json
import subprocess

import numpy as np

from firmware_app.drivers import bno055_registers as R
from firmware_app.flightlog import read_log
from skyline_sim.devices.bno055 import Bno055Emulator, Bno055UartStream
from skyline_sim.hil import cli_run_command
from skyline_sim.hwsim import FrameRing, ShmCapture


def test_uart_stream_frames_commands_split_anywhere():
    chip = Bno055Emulator(np.random.default_rng(0))
    s = Bno055UartStream(chip)
    read_id = bytes([R.UART_START, R.UART_READ, R.CHIP_ID, 1])
    out = b"".join(s.feed(read_id[i : i + 1]) for i in range(4))  # one byte at a time
    assert out == bytes([R.UART_READ_OK, 1, R.CHIP_ID_VALUE])
    out = s.feed(b"\x55" + read_id + read_id)  # junk, then two commands in one chunk
    assert out[:2] == bytes([R.UART_STATUS, R.UART_WRONG_START_BYTE])
    assert out[2:] == bytes([R.UART_READ_OK, 1, R.CHIP_ID_VALUE]) * 2


def test_frame_ring_hands_over_each_frame_once():
    ring = FrameRing(4, 6)
    try:
        cap = ShmCapture(FrameRing(4, 6, ring.name))
        assert cap.read() == (False, None)
        img = np.arange(72, dtype=np.uint8).reshape(4, 6, 3)
        ring.write(img, 123)
        ok, got = cap.read()
        assert ok and np.array_equal(got, img) and cap.capture_time_ns() == 123
        assert cap.read() == (False, None)  # nothing new
        ring.write(img + 1, 456)
        ring.write(img + 2, 789)  # the reader missed one: it gets the newest
        ok, got = cap.read()
        assert ok and np.array_equal(got, img + 2) and cap.capture_time_ns() == 789
        cap.release()
    finally:
        ring.close(unlink=True)


def _hammer(name: str, n: int) -> None:
    ring = FrameRing(4, 6, name)
    for k in range(1, n + 1):
        ring.write(np.full((4, 6, 3), k % 251, np.uint8), k * 1000)
    ring.close()


def test_frame_ring_never_pairs_a_frame_with_a_torn_stamp():
    # The writer in a process of its own (as the render process is): struct's pack_into
    # zeroes the header before it writes the fields, and a reader that caught that moment
    # once took a frame stamped 0 (a 10-minute soak). Every frame read must carry the stamp
    # it was written with.
    import multiprocessing as mp

    ring = FrameRing(4, 6)
    n = 200_000
    w = mp.get_context("spawn").Process(target=_hammer, args=(ring.name, n))
    w.start()
    try:
        cap = ShmCapture(FrameRing(4, 6, ring.name))
        reads = bad = 0
        while w.is_alive() or reads == 0:
            ok, img = cap.read()
            if not ok:
                continue
            reads += 1
            t = cap.capture_time_ns()
            if t <= 0 or t % 1000 or (t // 1000) % 251 != int(img[0, 0, 0]):
                bad += 1
        w.join(timeout=60)
        assert reads > 100, reads
        assert bad == 0, f"{bad} of {reads} frames read with a stamp not their own"
        cap.release()
    finally:
        ring.close(unlink=True)


def test_hwsim_board_runs_the_realtime_loop_on_ptys(tmp_path):
    log = tmp_path / "hw.mcap"
    p = subprocess.run(
        cli_run_command(
            "soak",
            "--no-camera",
            "--duration",
            "6",
            "--log",
            str(log),
            board="hwsim",
        ),
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["board"] == "hwsim" and out["ticks"] == 1200
    res = read_log(log)
    assert res.complete, res.summary()
    imu = res.topic("/imu")
    # the BNO055 over its UART pty in wall-clock time (a loaded CI machine loses some reads)
    assert len(imu) > 0.5 * 100 * 5
    loops = [m.data for m in res.topic("/loop")]
    assert sum(lr["servo"] is not None for lr in loops) > 0.5 * len(loops)  # Dynamixel pty
    texts = [m.data["text"] for m in res.topic("/status/text")]
    assert "servos: torque off (shutdown)" in texts
    assert any(t.startswith("gyro offset") for t in texts)  # held still, calibrated
    assert not res.topic("/sim/truth")  # a hardware-style log: nothing a rig cannot know
    # `evaluate --plot` plots it all the same (estimates, setpoint, servos, health)
    from skyline_gimbal.cli import main

    png = tmp_path / "hw.png"
    assert main(["evaluate", str(log), "--plot", str(png)]) == 0
    assert png.stat().st_size > 10_000


def test_hwsim_with_camera_runs_vision_in_its_own_process(tmp_path):
    """The wall-clock boards' default (SYS_VIS_PROC 1): frames go to the vision process
    through shared memory, its cues come back into the filter, control runs on them."""
    log = tmp_path / "cam.mcap"
    p = subprocess.run(
        cli_run_command("soak", "--duration", "12", "--log", str(log), board="hwsim"),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode == 0, p.stderr
    res = read_log(log)
    assert res.complete, res.summary()
    texts = [m.data["text"] for m in res.topic("/status/text")]
    assert "vision on CPU, own process" in texts, texts
    assert "skyline reference captured" in texts, texts
    assert not any(t.startswith("vision error") for t in texts), texts
    lines = [m.data for m in res.topic("/vision/line")]
    assert len(lines) > 20 and sum(x["skyline_valid"] for x in lines) > 10
    assert len(res.topic("/estimate/fusion")) > 100
    assert "control estimate: fusion" in texts


def test_hwsim_says_what_a_scenario_asks_for_that_it_does_not_emulate():
    from skyline_sim.hwsim import not_emulated
    from skyline_sim.scenario import load_scenario

    # the demo flies with an autopilot, on the field rig after its documented calibration
    auto, camera, cal = not_emulated(load_scenario("demo"))
    assert "[autopilot] is not emulated" in auto and "--board sim" in auto
    assert "camera errors" in camera
    assert "calibrated = true is not applied" in cal
    assert not_emulated(load_scenario("soak")) == []
