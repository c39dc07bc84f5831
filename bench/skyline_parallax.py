"""How far the vehicle's own translation moves the skyline: the parallax that a skyline
panorama (firmware_app/vision/panorama.py) must gate.

Ground-truth sky masks (MuJoCo segmentation) of the `turning` scenarios' mountain world
(terrain seed 7), 320×240, the camera level. At each of 8 headings the reference is the
view from the origin; the camera is then moved by d metres forward (towards the skyline)
and sideways, at the same attitude, and the current skyline is registered against the
reference (SKY_MODE 1, as the firmware does). The truth is level, so the registered roll and
pitch are the parallax's error. Beside it, the panorama's gate model: tan|ε|·d / D, with
ε the reference skyline's median elevation and D = SKY_PANO_DIST_M, the nearest ridge's
assumed distance (a ridge of elevation ε at distance D rises by about tan ε·d/D when
approached by d).

    MUJOCO_GL=egl python bench/skyline_parallax.py [--alt 500 120]
"""

from __future__ import annotations

import argparse
import math
import os

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

DISTS = [3.0, 10.0, 30.0, 100.0, 300.0, 1000.0]
HEADINGS = 8


def views(alt: float):
    """{heading k: (reference mask, {(direction, d): mask})}."""
    import mujoco

    from skyline_sim.devices.camera import CameraEmulator
    from skyline_sim.hil import DEFAULT_CACHE
    from skyline_sim.terrain import WorldConfig, build_scene

    scene, h, _ = build_scene(WorldConfig(terrain_seed=7, clouds=0.0), DEFAULT_CACHE)
    m = mujoco.MjModel.from_xml_path(str(scene))
    m.hfield_data[:] = h.ravel().astype(np.float32)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    cam = CameraEmulator(m, d, 320, 240, np.random.default_rng(0))

    def shot(x: float, y: float, yaw: float) -> np.ndarray:
        d.qpos[:6] = [x, y, alt, yaw, 0.0, 0.0]  # vehicle x, y, z, yaw, pitch, roll
        d.qpos[6:8] = 0.0
        mujoco.mj_forward(m, d)
        return cam.sky_mask()

    out = {}
    for k in range(HEADINGS):
        yaw = 2 * math.pi * k / HEADINGS
        fwd = np.array([math.cos(yaw), math.sin(yaw)])
        side = np.array([-fwd[1], fwd[0]])
        moved = {}
        for name, u in (("forward", fwd), ("sideways", side)):
            for dist in DISTS:
                p = u * dist
                moved[(name, dist)] = shot(float(p[0]), float(p[1]), yaw)
        out[k] = (shot(0.0, 0.0, yaw), moved)
    cam.release()
    return out


def score(alt: float, dist_m: float) -> None:
    from firmware_app.estimation.geometry import PinholeCamera
    from firmware_app.estimation.panorama import skyline_elevation
    from firmware_app.estimation.skyline import SkylineTracker

    cam = PinholeCamera.from_fovy(math.radians(48.8), 320, 240)
    rng = np.random.default_rng(0)
    rows: dict = {}
    elevs = []
    for ref_mask, moved in views(alt).values():
        trk = SkylineTracker(cam)
        ref = trk.fit(0, ref_mask.astype(np.float32), None, rng)
        if ref is None:
            continue
        trk.set_reference(ref, 0.0, 0.0, None, 0.0)
        eps = skyline_elevation((cam.fy, cam.cx, cam.cy, cam.width), ref.boundary, 0.0, 0.0)
        elevs.append(eps)
        for key, mask in moved.items():
            trk.state.history.clear()
            trk.state.psi, trk.state.psi_yaw = 0.0, 0.0
            obs = trk.observe(0, mask.astype(np.float32), None, rng, yaw_rad=0.0)
            err = max(abs(obs.roll_rad), abs(obs.pitch_rad)) if obs.valid else math.nan
            gate = math.tan(abs(eps)) * key[1] / dist_m
            rows.setdefault(key, []).append((err, gate, obs.valid))
    print(
        f"altitude {alt:.0f} m: skyline elevation median {math.degrees(np.median(elevs)):+.2f}° "
        f"(range {math.degrees(min(elevs)):+.2f} .. {math.degrees(max(elevs)):+.2f}°), "
        f"{len(elevs)} headings; gate model D = {dist_m:.0f} m"
    )
    print(
        f"{'motion':>9} {'d (m)':>7} {'valid':>6} {'err median':>11} {'err max':>9} "
        f"{'gate median':>12} {'max err/gate':>13}   (mrad)"
    )
    for (name, dist), r in sorted(rows.items()):
        a = np.array([(e, g) for e, g, v in r if v])
        n_ok = sum(v for *_, v in r)
        if len(a) == 0:
            print(f"{name:>9} {dist:>7.0f} {n_ok:>4}/{len(r)}")
            continue
        ratio = float(np.max(a[:, 0] / np.maximum(a[:, 1], 1e-9)))
        print(
            f"{name:>9} {dist:>7.0f} {n_ok:>4}/{len(r)} {1e3 * np.median(a[:, 0]):>11.3f} "
            f"{1e3 * np.max(a[:, 0]):>9.3f} {1e3 * np.median(a[:, 1]):>12.3f} {ratio:>13.2f}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--alt", type=float, nargs="+", default=[500.0, 120.0])
    ap.add_argument("--dist", type=float, default=3000.0, help="the gate model's D (m)")
    a = ap.parse_args()
    for alt in a.alt:
        score(alt, a.dist)


if __name__ == "__main__":
    main()
