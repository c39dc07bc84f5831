"""Camera overlay video of a flight log: `skyline-gimbal evaluate LOG --video OUT.webm`.

The video is one that browsers play: VP9 in WebM (`.webm`, which the OpenCV wheels' FFmpeg
encodes), or H.264 in MP4 (`.mp4`) where the OpenCV build has an H.264 encoder (a
system OpenCV with GStreamer or a licensed FFmpeg; the PyPI wheels have none, and the
error says to write `.webm`). MPEG-4 Part 2 (`mp4v`), which Chromium does not play, is
not written.

Each logged camera frame with
- the sky mask's contour (green), recomputed by the shipped segmenter from the logged JPEG
  (the cleaned mask, as the skyline cue sees it);
- the skyline line the firmware fitted for that frame (yellow, from /vision/line);
- the horizon of the estimated attitude (blue: fused, or IMU-only when fusion was not
  valid) against the true horizon (red, sim logs only);
- the optical flow's ground velocity (magenta arrows, from /vision/flow): where a grid of
  ground points moves in FLOW_ARROW_S of the measured velocity with the rotation left
  out, on the fused attitude and the barometer's height, and the speed as text;
- the skyline reference the relative cue registers against (cyan, from
  /vision/reference): its skyline points turned from the reference's attitude and
  heading into this frame's estimated ones (the heading is the IMU's), so where the
  estimate is right it lies on the frame's own skyline (off it by the parallax, and
  sideways by the heading's drift), with its panorama entry and its depth in the
  hand-over chain as text ("back" where the view returned to a stored reference).
The horizon of a camera at roll φ and pitch θ is v = c_y − tan φ (u − c_x) − f tan θ / cos φ.

Frames are logged one in SYS_FRAME_LOG_N (20 by default: 1 fps at 20 Hz); set it to 1 for
a full-rate video.
"""

from __future__ import annotations

import base64
import math
from pathlib import Path

import numpy as np

from firmware_app.flightlog import read_log


class OverlayError(RuntimeError):
    pass


def _series(res, topic: str, keys: tuple[str, ...], valid_only: bool = True):
    rows = [m.data for m in res.topic(topic) if not valid_only or m.data.get("valid", True)]
    if not rows:
        return None
    t = np.array([r["t_ns"] for r in rows], float)
    return t, {k: np.array([r[k] for r in rows], float) for k in keys}


def _at(series, t: float, key: str, max_dt_ns: float = 0.2e9) -> float | None:
    if series is None:
        return None
    ts, vals = series
    i = int(np.searchsorted(ts, t))
    best = min((j for j in (i - 1, i) if 0 <= j < len(ts)), key=lambda j: abs(ts[j] - t))
    return float(vals[key][best]) if abs(ts[best] - t) <= max_dt_ns else None


def horizon_points(roll: float, pitch: float, w: int, h: int, fovy: float):
    f = 0.5 * h / math.tan(0.5 * fovy)
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    c = math.cos(roll)
    if abs(c) < 1e-6:
        return None
    v0 = cy - math.tan(roll) * (0 - cx) - f * math.tan(pitch) / c
    v1 = cy - math.tan(roll) * (w - 1 - cx) - f * math.tan(pitch) / c
    return (0, int(round(v0))), (w - 1, int(round(v1)))


FLOW_ARROW_S = 5.0


def flow_arrows(roll, pitch, heading, height_m, v_enu, w, h, fovy, dt_s=FLOW_ARROW_S):
    """Image segments ((u0, v0), (u1, v1)) of ground points on a grid below the horizon
    and where the velocity v_enu carries them (relative to the camera) in dt_s."""
    from firmware_app.estimation.geometry import PinholeCamera
    from firmware_app.estimation.ground_flow import camera_to_world

    cam = PinholeCamera.from_fovy(fovy, w, h)
    R = camera_to_world(roll, pitch, heading)
    uu, vv = np.meshgrid(np.linspace(w * 0.1, w * 0.9, 7), np.linspace(h * 0.1, h * 0.95, 8))
    uv = np.stack([uu.ravel(), vv.ravel()], 1)
    rays = cam.unproject(uv) @ R.T
    below = rays[:, 2] < -0.05
    P = rays[below] * (height_m / -rays[below, 2:3])  # ground points, camera at the origin
    moved = P - np.array([v_enu[0], v_enu[1], 0.0]) * dt_s
    p1 = cam.project(moved @ R)
    out = []
    for a, b in zip(uv[below], p1):
        if np.all(np.isfinite(b)) and abs(b[0]) < 4 * w and abs(b[1]) < 4 * h:
            out.append(((round(a[0]), round(a[1])), (round(b[0]), round(b[1]))))
    return out


def reference_in_view(ref: dict, roll, pitch, yaw, w, h, fovy) -> np.ndarray | None:
    """A /vision/reference record's skyline points (px) as a camera at (roll, pitch, yaw)
    sees them, rows of (u, v); None where it has none in front of the camera."""
    from firmware_app.estimation.geometry import R_BODY_CAM, PinholeCamera, euler_zyx_to_rotmat

    b = np.asarray(ref.get("boundary") or [], float).reshape(-1, 2)
    if len(b) == 0 or ref.get("yaw_rad") is None or ref.get("roll_rad") is None:
        return None
    cam = PinholeCamera.from_fovy(fovy, w, h)
    r_ref = euler_zyx_to_rotmat(ref["yaw_rad"], ref["pitch_rad"], ref["roll_rad"]) @ R_BODY_CAM
    r_now = euler_zyx_to_rotmat(yaw, pitch, roll) @ R_BODY_CAM
    q = cam.unproject(b) @ r_ref.T @ r_now  # rows: world rays, then in the current camera
    ahead = q[:, 2] > 1e-6
    if not np.any(ahead):
        return None
    return cam.project(q[ahead])


# what a browser plays, by the file's extension: (fourcc, container's name)
VIDEO_CODECS = {".webm": ("VP90", "VP9 in WebM"), ".mp4": ("avc1", "H.264 in MP4")}


def open_video_writer(out_path: str | Path, fps: float, size: tuple[int, int]):
    """An OpenCV VideoWriter for a browser-playable video, or OverlayError saying why not."""
    import cv2

    ext = Path(out_path).suffix.lower()
    if ext not in VIDEO_CODECS:
        raise OverlayError(f"{out_path}: write a .webm (VP9) or .mp4 (H.264) video")
    fourcc, what = VIDEO_CODECS[ext]
    writer = cv2.VideoWriter(str(out_path), cv2.VideoWriter_fourcc(*fourcc), fps, size)
    if not writer.isOpened():
        hint = " (this OpenCV has no H.264 encoder: write .webm)" if ext == ".mp4" else ""
        raise OverlayError(f"cannot write {out_path} as {what}{hint}")
    return writer


def write_video(log_path: str | Path, out_path: str | Path, fps: float = 10.0) -> int:
    """Render the overlay video; returns the number of frames written."""
    import cv2

    from firmware_app.app import build_param_table
    from firmware_app.estimation.segmenter import Segmenter
    from firmware_app.estimation.skyline import clean_mask

    res = read_log(log_path)
    frames = res.topic("/camera/image")
    if not frames:
        raise OverlayError(
            f"{log_path}: no camera frames in the log (run with a camera; SYS_FRAME_LOG_N > 0)"
        )
    fovy = float(
        next(
            (m.data["value"] for m in res.topic("/params/initial") if m.data["name"] == "CAM_FOVY"),
            build_param_table().get("CAM_FOVY"),
        )
    )
    truth = _series(res, "/sim/truth", ("cam_roll_rad", "cam_pitch_rad"), valid_only=False)
    fused = _series(res, "/estimate/fusion", ("roll_rad", "pitch_rad"))
    refs = [m.data for m in res.topic("/vision/reference")]
    ref_t = np.array([float(x["t_ns"]) for x in refs])
    imu = _series(res, "/estimate/imu", ("roll_rad", "pitch_rad", "yaw_rad"))
    lines = {m.data["t_ns"]: m.data for m in res.topic("/vision/line")}
    flows = [m.data for m in res.topic("/vision/flow") if m.data.get("valid")]
    baro = _series(res, "/baro", ("alt_m",))
    ground_alt = float(
        next(
            (
                m.data["value"]
                for m in res.topic("/params/initial")
                if m.data["name"] == "FLOW_GROUND_ALT"
            ),
            0.0,
        )
    )
    seg = Segmenter()
    writer = None
    n = 0
    try:
        for m in frames:
            buf = np.frombuffer(base64.b64decode(m.data["data"]), np.uint8)
            bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
            if bgr is None:
                continue
            h, w = bgr.shape[:2]
            t = float(m.log_time_ns)
            if writer is None:
                writer = open_video_writer(out_path, fps, (w, h))
            mask = seg(np.ascontiguousarray(bgr[..., ::-1]))
            if mask.valid:
                sky = clean_mask(mask.prob > 0.5).astype(np.uint8)
                sky = cv2.resize(sky, (w, h), interpolation=cv2.INTER_NEAREST)
                cs, _ = cv2.findContours(sky, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
                cv2.drawContours(bgr, cs, -1, (0, 200, 0), 1)
            ln = lines.get(int(t))
            if ln and ln.get("m") is not None:
                p0 = (0, int(round(ln["b"])))
                p1 = (w - 1, int(round(ln["m"] * (w - 1) + ln["b"])))
                cv2.line(bgr, p0, p1, (0, 220, 255), 1)
            label = "fusion"
            r, p = _at(fused, t, "roll_rad"), _at(fused, t, "pitch_rad")
            if r is None:
                label, r, p = "imu", _at(imu, t, "roll_rad"), _at(imu, t, "pitch_rad")
            text = [f"t {t * 1e-9:7.2f} s"]
            if r is not None:
                hp = horizon_points(r, p, w, h, fovy)
                if hp:
                    cv2.line(bgr, *hp, (255, 80, 0), 1)
                text.append(f"{label} r {math.degrees(r):+6.2f} p {math.degrees(p):+6.2f}")
            fl = next((f for f in reversed(flows) if 0 <= t - f["t1_ns"] < 1.5e9), None)
            alt = _at(baro, t, "alt_m", 1e9)
            if fl is not None and r is not None and alt is not None:
                v = (fl["ve_m_s"], fl["vn_m_s"])
                for a, b in flow_arrows(r, p, fl["heading_rad"], alt - ground_alt, v, w, h, fovy):
                    cv2.arrowedLine(bgr, a, b, (255, 0, 255), 1, tipLength=0.2)
                text.append(f"flow {math.hypot(*v):5.1f} m/s")
            k = int(np.searchsorted(ref_t, t, side="right")) - 1
            yaw = _at(imu, t, "yaw_rad")  # the heading is the IMU's (the fusion's is too)
            if k >= 0 and r is not None and yaw is not None:
                uv = reference_in_view(refs[k], r, p, yaw, w, h, fovy)
                if uv is not None and len(uv) > 1:
                    cv2.polylines(bgr, [uv.round().astype(np.int32)], False, (255, 255, 0), 1)
                ref = refs[k]
                how = "back" if ref["why"] == "panorama" else ref["why"]
                text.append(f"ref #{ref.get('entry')} depth {ref.get('depth')} ({how})")
            tr, tp = _at(truth, t, "cam_roll_rad"), _at(truth, t, "cam_pitch_rad")
            if tr is not None:
                hp = horizon_points(tr, tp, w, h, fovy)
                if hp:
                    cv2.line(bgr, *hp, (0, 0, 255), 1)
                text.append(f"true   r {math.degrees(tr):+6.2f} p {math.degrees(tp):+6.2f}")
            for i, s in enumerate(text):
                cv2.putText(
                    bgr, s, (4, 12 + 12 * i), cv2.FONT_HERSHEY_PLAIN, 0.8, (255, 255, 255), 1
                )
            writer.write(bgr)
            n += 1
    finally:
        if writer is not None:
            writer.release()
    return n
