"""HIL real-time factor: simulated seconds per wall second, with a 20 Hz camera at
320×240 and 640×480 (and without a camera), itemised by stage. The peer is the wall
clock: a ratio ≥ 1.0 means the simulator keeps up with real time on this machine."""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from skyline_sim.hil import run_scenario  # noqa: E402
from skyline_sim.scenario import load_scenario  # noqa: E402


def one(width: int | None, height: int | None, duration: float, vision: bool) -> dict:
    from dataclasses import replace

    from firmware_app.app import build_param_table

    sc = load_scenario("demo")
    cam = sc.camera if width is None else replace(sc.camera, width=width, height=height)
    sc = replace(sc, camera=cam)
    # Time the camera emulator separately by wrapping its capture.
    from skyline_sim.devices import camera as camdev

    spent = {"render": 0.0}
    orig = camdev.CameraEmulator.capture

    def timed(self, *a, **k):
        t = time.perf_counter()
        try:
            return orig(self, *a, **k)
        finally:
            spent["render"] += time.perf_counter() - t

    camdev.CameraEmulator.capture = timed
    with tempfile.TemporaryDirectory() as d:  # with logging, as `make run` does
        try:
            table = build_param_table()
            table.set_now("FUS_VISION", int(vision), "bench")
            s = run_scenario(
                sc,
                table,
                log_path=Path(d) / "b.mcap",
                duration_s=duration,
                camera=width is not None,
            )
        finally:
            camdev.CameraEmulator.capture = orig
    return {
        "rtf": s.realtime_factor,
        "wall_s": s.wall_s,
        "sim_s": s.sim_s,
        "camera_s": spent["render"],
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    rows = {}
    configs = (
        ("no camera", None, None, False),
        ("320x240", 320, 240, False),
        ("320x240+vision", 320, 240, True),
        ("640x480", 640, 480, False),
        ("640x480+vision", 640, 480, True),
    )
    for label, w, h, vis in configs:
        runs = [one(w, h, args.duration, vis) for _ in range(args.repeats)]
        rtf = statistics.median(r["rtf"] for r in runs)
        cam_share = statistics.median(r["camera_s"] / r["wall_s"] for r in runs)
        rows[label] = {
            "realtime_factor_median": round(rtf, 3),
            "camera_share_of_wall": round(cam_share, 3),
            "ratio_to_realtime": round(rtf / 1.0, 3),
        }
        print(
            f"HIL demo {label:>9}: {rtf:5.2f}x real time (median of {args.repeats} x "
            f"{args.duration:.0f} s), camera emulation {100 * cam_share:4.1f} % of wall time; "
            f"ratio to real time {rtf:.2f}"
        )
    print(json.dumps({"hil_realtime": rows}))


if __name__ == "__main__":
    main()
