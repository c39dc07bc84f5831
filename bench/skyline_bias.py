"""How far curved mountain skylines bias the thesis's straight-line skyline model.

Ground-truth sky masks (MuJoCo segmentation) at known camera attitudes, 320×240, from a
hovering camera (400 m) at 8 headings. For each heading the reference is the level view;
then the camera rolls (±5…±30°) and pitches (±4°). We report the relative skyline cue's
error (roll, pitch) against the truth, on the mountain world and on the flat world, whose
horizon really is a straight line (the peer: the model's own error floor).

    python bench/skyline_bias.py
"""

from __future__ import annotations

import math
import os

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

ROLLS = [5.0, 10.0, 20.0, 30.0]
PITCH = 4.0


def masks(terrain: str, headings: int = 8):
    import mujoco

    from skyline_sim.devices.camera import CameraEmulator
    from skyline_sim.hil import DEFAULT_CACHE
    from skyline_sim.terrain import WorldConfig, build_scene

    scene, h, _ = build_scene(WorldConfig(terrain=terrain, clouds=0.0), DEFAULT_CACHE)
    m = mujoco.MjModel.from_xml_path(str(scene))
    m.hfield_data[:] = h.ravel().astype(np.float32)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    cam = CameraEmulator(m, d, 320, 240, np.random.default_rng(0))
    out = []
    for k in range(headings):
        yaw = 2 * math.pi * k / headings
        views = []
        for r, p in [(0.0, 0.0)] + [(s * r, s * PITCH) for r in ROLLS for s in (1, -1)]:
            # vehicle joints: x, y, z, yaw, pitch, roll (FLU, ZYX)
            d.qpos[:6] = [0, 0, 400, yaw, math.radians(p), math.radians(r)]
            d.qpos[6:8] = 0.0
            mujoco.mj_forward(m, d)
            views.append((cam.sky_mask(), math.radians(r), math.radians(p)))
        out.append(views)
    cam.release()
    return out


def score(views_by_heading, mode: int):
    from firmware_app.estimation.geometry import PinholeCamera
    from firmware_app.estimation.skyline import SkylineParams, SkylineTracker

    cam = PinholeCamera.from_fovy(math.radians(48.8), 320, 240)
    rng = np.random.default_rng(0)
    rows = {r: [] for r in ROLLS}
    for views in views_by_heading:
        trk = SkylineTracker(cam, SkylineParams(mode=mode))
        ref = trk.fit(0, views[0][0].astype(np.float32), None, rng)
        if ref is None:
            continue
        trk.set_reference(ref, 0.0, 0.0, None)
        for mask, r, p in views[1:]:
            trk.state.history.clear()
            obs = trk.observe(0, mask.astype(np.float32), None, rng)
            if obs.valid:
                rows[round(abs(math.degrees(r)))].append(
                    (math.degrees(obs.roll_rad - r), math.degrees(obs.pitch_rad - p))
                )
    return rows


def main() -> None:
    views = {t: masks(t) for t in ("mountains", "flat")}
    for mode, name in ((0, "straight-line model (thesis)"), (1, "curve registration (SKY_MODE 1)")):
        table(name, {t: score(v, mode) for t, v in views.items()})


def table(name: str, res: dict) -> None:
    print(f"{name}: relative skyline error RMS (deg) vs |roll|, pitch ±4°, 8 headings, GT masks")
    print(
        f"{'|roll|':>7} {'mountains roll':>15} {'pitch':>8} {'flat roll':>10} {'pitch':>8}"
        f" {'ratio':>7}"
    )
    for r in ROLLS:
        mo = np.array(res["mountains"][r])
        fl = np.array(res["flat"][r])
        rms = lambda a, i: float(np.sqrt(np.mean(a[:, i] ** 2))) if len(a) else float("nan")  # noqa: E731
        mr, mp, fr, fp = rms(mo, 0), rms(mo, 1), rms(fl, 0), rms(fl, 1)
        ratio = max(mr, mp) / max(fr, fp, 1e-6)
        print(f"{r:>6.0f}° {mr:>15.3f} {mp:>8.3f} {fr:>10.3f} {fp:>8.3f} {ratio:>6.1f}x")


if __name__ == "__main__":
    main()
