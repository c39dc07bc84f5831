"""Per-frame vision cost at 640×480 capture (segmenter incl. resize, skyline cue, ground-plane
cue, optical-flow ground velocity), and the particle-filter update at the default N,
medians over repeated runs. Peers: the frame budget (50 ms at 20 Hz; the issue's target
is 25 ms for the whole vision step) and the 1 ms PF target.

The flow is timed on a sequence of consecutive frames (400 m, 25 m/s, 20 Hz, a slow
turn): its cost is the frame-to-frame tracking of every frame plus, once per keyframe
interval, the corner detection and the fit; the median is of every frame's cost and the
mean is reported beside it.

The issue's figure is the whole step as the vision process runs it:
`VisionPipeline.process` (segmenter, skyline, ground plane, flow, with the default
parameter table) timed per frame on the consecutive sequence, at the camera's capture
size (the scenarios' 320×240) and at 640×480; median and p90 of every frame over
`--reps` passes. The itemised sum above is of separate medians and does not add up to
the whole step exactly."""

from __future__ import annotations

import json
import math
import os
import statistics
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def frames(n: int = 20) -> list[np.ndarray]:
    import mujoco

    from skyline_sim.devices.camera import CameraEmulator
    from skyline_sim.hil import DEFAULT_CACHE
    from skyline_sim.terrain import WorldConfig, build_scene

    scene, h, _ = build_scene(WorldConfig(), DEFAULT_CACHE)
    m = mujoco.MjModel.from_xml_path(str(scene))
    m.hfield_data[:] = h.ravel().astype(np.float32)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    cam = CameraEmulator(m, d, 640, 480, np.random.default_rng(0))
    out = []
    for k in range(n):
        d.qpos[:6] = [
            0,
            0,
            400,
            0.3 * k,
            math.radians(5 * math.sin(k)),
            math.radians(10 * math.cos(k)),
        ]
        mujoco.mj_forward(m, d)
        cam.capture(0, d.sensor("imu_quat").data.copy(), np.zeros(3))
        ok, bgr = cam.read()
        out.append(np.ascontiguousarray(bgr[..., ::-1]))
    cam.release()
    return out


def sequence(n: int = 40, width: int = 640, height: int = 480):
    """Consecutive frames of a vehicle flying at 400 m, 25 m/s, turning 4.5 deg/s, and the
    camera's (roll, pitch, yaw) for each: what the optical flow sees at 20 Hz."""
    import mujoco

    from firmware_app.estimation.geometry import quat_to_euler_zyx
    from skyline_sim.devices.camera import CameraEmulator
    from skyline_sim.hil import DEFAULT_CACHE
    from skyline_sim.terrain import WorldConfig, build_scene

    scene, h, _ = build_scene(WorldConfig(terrain="flat"), DEFAULT_CACHE)
    m = mujoco.MjModel.from_xml_path(str(scene))
    m.hfield_data[:] = h.ravel().astype(np.float32)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    cam = CameraEmulator(m, d, width, height, np.random.default_rng(0))
    out, x, y, yaw = [], 0.0, 0.0, 0.0
    for _ in range(n):
        d.qpos[:6] = [x, y, 400, yaw, math.radians(-3.0), 0.0]
        mujoco.mj_forward(m, d)
        q = d.sensor("imu_quat").data.copy()
        cam.capture(0, q, np.zeros(3))
        ok, bgr = cam.read()
        yw, p, r = quat_to_euler_zyx(q)
        out.append((np.ascontiguousarray(bgr[..., ::-1]), (r, p, yw)))
        x, y = x + 1.25 * math.cos(yaw), y + 1.25 * math.sin(yaw)
        yaw += math.radians(4.5) / 20
    cam.release()
    return out


def whole_step(seq, reps: int = 3) -> list[float]:
    """Seconds per frame of `VisionPipeline.process` over `seq` (frames, attitudes),
    `reps` passes, each with a new pipeline (the first skyline reference and the flow's
    keyframes come again)."""
    from firmware_app.estimation.segmenter import Segmenter
    from firmware_app.param_table import build_param_table
    from firmware_app.records import Frame
    from firmware_app.vision.pipeline import pipeline_from_table

    table = build_param_table()
    seg = Segmenter(params=table.snapshot("SEG_"))
    out = []
    for _rep in range(reps):
        pipe = pipeline_from_table(seg, table)
        rng = np.random.default_rng(0)
        for k, (img, att) in enumerate(seq):
            frame = Frame(int(k * 5e7), img, k)
            t0 = time.perf_counter()
            pipe.process(frame, rng, 400.0, att[2], att)
            out.append(time.perf_counter() - t0)
    return out


def main() -> None:
    import argparse

    import cv2

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=3, help="passes of the whole-step sequence")
    args = ap.parse_args()

    from firmware_app.estimation.geometry import PinholeCamera
    from firmware_app.estimation.ground_plane import GroundParams, ground_observation
    from firmware_app.estimation.particle_filter import ParticleFilter, PfParams
    from firmware_app.estimation.segmenter import Segmenter
    from firmware_app.estimation.skyline import SkylineTracker

    imgs = frames()
    seg = Segmenter()
    cam = PinholeCamera.from_fovy(math.radians(48.8), 640, 480)
    trk = SkylineTracker(cam)
    gp = GroundParams()
    rng = np.random.default_rng(0)
    t_seg, t_sky, t_gnd = [], [], []
    for k in range(200):
        img = imgs[k % len(imgs)]
        t0 = time.perf_counter()
        mask = seg(img)
        t1 = time.perf_counter()
        gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        trk.state.history.clear()
        if trk.state.ref is None:
            trk.set_reference(trk.fit(0, mask.prob, gray, rng), 0.0, 0.0, None)
        trk.observe(0, mask.prob, gray, rng)  # line fit + curve registration (SKY_MODE 1)
        fit = trk.state.frame_fit
        t2 = time.perf_counter()
        ground_observation(0, fit, cam, 400.0, gp)
        t3 = time.perf_counter()
        t_seg.append(t1 - t0)
        t_sky.append(t2 - t1)
        t_gnd.append(t3 - t2)
    from firmware_app.estimation.ground_flow import GroundFlow

    seq = sequence()
    masks = [seg(img).prob for img, _ in seq[:1]]
    ground = cv2.resize(masks[0], (640, 480)) < 0.5
    t_flow = []
    valid = 0
    for _rep in range(3):
        gf = GroundFlow(cam)
        for k, (img, att) in enumerate(seq):
            gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
            t0 = time.perf_counter()
            r = gf.observe(int(k * 5e7), gray, ground, att, 400.0)
            t_flow.append(time.perf_counter() - t0)
            valid += bool(r is not None and r.valid)
    pf = ParticleFilter(PfParams())
    pf.reset(0.0, 0.0, rng)
    t_pf = []
    for _ in range(500):
        t0 = time.perf_counter()
        pf.predict(1e-4, -1e-4, 0.01, rng)
        pf.update([(0.01, -0.01, 1e-5)], rng)
        pf.estimate()
        t_pf.append(time.perf_counter() - t0)
    ms = lambda v: statistics.median(v) * 1000  # noqa: E731
    flow_mean = statistics.fmean(t_flow) * 1000
    total = ms(t_seg) + ms(t_sky) + ms(t_gnd) + flow_mean
    print(
        f"vision @640x480: segmenter {ms(t_seg):.2f} ms + skyline {ms(t_sky):.2f} ms + "
        f"ground plane {ms(t_gnd):.3f} ms + optical flow {flow_mean:.2f} ms (mean; median "
        f"{ms(t_flow):.2f}, max {max(t_flow) * 1000:.1f}) = {total:.2f} ms per frame "
        f"(segmenter, skyline, ground: medians of 200; flow: {len(t_flow)} frames, "
        f"{valid} velocities); ratio to the 25 ms target {total / 25:.2f}"
    )
    print(
        f"particle filter N={pf.params.n}: predict+update+estimate {ms(t_pf):.3f} ms "
        f"(median of 500); ratio to the 1 ms target {ms(t_pf):.2f}"
    )
    whole = {}
    for w, h in ((320, 240), (640, 480)):
        ts = whole_step(seq if w == 640 else sequence(width=w, height=h), args.reps)
        p90 = float(np.percentile(ts, 90)) * 1000
        whole[f"{w}x{h}"] = (ms(ts), p90)
        print(
            f"whole vision step (VisionPipeline.process) @{w}x{h}: median {ms(ts):.2f} ms, "
            f"p90 {p90:.2f} ms, max {max(ts) * 1000:.1f} ms ({len(ts)} frames, "
            f"{args.reps} passes); ratio of the median to the 25 ms target {ms(ts) / 25:.2f}"
        )
    print(
        json.dumps(
            {
                "vision_speed": {
                    "whole_320x240_median_ms": round(whole["320x240"][0], 3),
                    "whole_320x240_p90_ms": round(whole["320x240"][1], 3),
                    "whole_640x480_median_ms": round(whole["640x480"][0], 3),
                    "whole_640x480_p90_ms": round(whole["640x480"][1], 3),
                    "segmenter_ms": round(ms(t_seg), 3),
                    "skyline_ms": round(ms(t_sky), 3),
                    "pf_ms": round(ms(t_pf), 4),
                    "ground_plane_ms": round(ms(t_gnd), 4),
                    "flow_mean_ms": round(flow_mean, 3),
                    "flow_median_ms": round(ms(t_flow), 3),
                }
            }
        )
    )


if __name__ == "__main__":
    main()
