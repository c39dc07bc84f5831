"""`evaluate --video`: the overlay video of a short vision run."""

from __future__ import annotations

import cv2

from firmware_app.flightlog import read_log
from skyline_gimbal.cli import main
from skyline_sim.hil import run_scenario
from skyline_sim.scenario import parse_scenario


def test_overlay_video_from_a_vision_run(tmp_path):
    sc = parse_scenario(
        {
            "scenario": {"name": "ov", "duration_s": 3.0, "seed": 2},
            "motion": {"keyframes": [[0.0, 0, 0, 0], [1.5, 0, 0, 0], [3.0, 8, -3, 0]]},
            "vehicle": {"altitude_m": 400.0},
            "camera": {"enabled": True, "width": 160, "height": 120, "rate_hz": 10},
            "control": {"mode": "hold"},
            "params": {"SYS_FRAME_LOG_N": 2, "CAM_REF_AFTER_S": 0.5},
        }
    )
    log = tmp_path / "ov.mcap"
    run_scenario(sc, log_path=log)
    res = read_log(log)
    assert res.topic("/vision/line")
    out = tmp_path / "ov.webm"
    assert main(["evaluate", str(log), "--video", str(out)]) == 0
    cap = cv2.VideoCapture(str(out))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, frame = cap.read()
    assert ok and frame.shape == (120, 160, 3)
    assert n == len(res.topic("/camera/image")) >= 10
    # read back, it is VP9 (in WebM): a codec Chromium plays
    assert int(cap.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little") == b"VP90"
    assert main(["evaluate", str(log), "--video", str(tmp_path / "ov.avi")]) == 1  # mp4v/avi: no
    missing = tmp_path / "none.mcap"
    log2 = tmp_path / "nocam.mcap"
    run_scenario(sc, log_path=log2, camera=False, duration_s=1.0)
    assert main(["evaluate", str(log2), "--video", str(missing)]) == 1


def test_oracle_masks_feed_the_cues_ground_truth(tmp_path):
    sc = parse_scenario(
        {
            "scenario": {"name": "or", "duration_s": 3.0, "seed": 2},
            "motion": {"keyframes": [[0.0, 0, 0, 0], [1.5, 0, 0, 0], [3.0, 8, -3, 0]]},
            "vehicle": {"altitude_m": 400.0},
            "camera": {"enabled": True, "width": 160, "height": 120, "rate_hz": 10},
            "control": {"mode": "hold"},
            "params": {"CAM_REF_AFTER_S": 0.5},
        }
    )
    log = tmp_path / "or.mcap"
    summ = run_scenario(sc, log_path=log, oracle_masks=True)
    assert any("ORACLE" in n for n in summ.notes)
    from skyline_sim.evaluate import evaluate_log

    sky = evaluate_log(log)["estimation"]["skyline"]
    assert sky is not None and sky["samples"] >= 10
    assert max(sky["roll_rmse_rad"], sky["pitch_rmse_rad"]) < 0.01


def test_flow_arrows_expand_from_the_direction_of_flight():
    """Flying forward (east, heading 0) at 10 m/s and 100 m, camera pitched 0.2 rad down:
    the ground below the horizon streams down and away from the centre column."""
    import math

    from skyline_sim.overlay import flow_arrows

    arrows = flow_arrows(0.0, 0.2, 0.0, 100.0, (10.0, 0.0), 320, 240, math.radians(48.8))
    assert len(arrows) > 20
    for (u0, v0), (u1, v1) in arrows:
        assert v1 > v0  # nearer: lower in the image
        if abs(u0 - 159.5) > 30:
            assert (u1 - 159.5) * (u0 - 159.5) > 0 and abs(u1 - 159.5) >= abs(u0 - 159.5)
    assert flow_arrows(0.0, 0.2, 0.0, 100.0, (0.0, 0.0), 320, 240, 0.85) == [
        (a, a) for a, _ in flow_arrows(0.0, 0.2, 0.0, 100.0, (0.0, 0.0), 320, 240, 0.85)
    ]  # no velocity, no motion


def test_the_reference_skyline_is_drawn_where_the_current_view_sees_it():
    """A reference taken level at heading 0, seen from a camera rolled 5° and turned 3°
    left: its points land where that camera projects the same world directions, and a
    camera at the reference's own attitude sees them where they were."""
    import math

    import numpy as np

    from firmware_app.estimation.geometry import R_BODY_CAM, PinholeCamera, euler_zyx_to_rotmat
    from skyline_sim.overlay import reference_in_view

    fovy = math.radians(48.8)
    cam = PinholeCamera.from_fovy(fovy, 320, 240)
    b = np.c_[np.linspace(10, 310, 12), 100 + 10 * np.sin(np.linspace(0, 3, 12))]
    ref = {"boundary": b.tolist(), "roll_rad": 0.0, "pitch_rad": 0.0, "yaw_rad": 0.0}
    same = reference_in_view(ref, 0.0, 0.0, 0.0, 320, 240, fovy)
    assert np.allclose(same, b, atol=1e-6)
    r, y = math.radians(5.0), math.radians(3.0)
    uv = reference_in_view(ref, r, 0.0, y, 320, 240, fovy)
    world = cam.unproject(b) @ R_BODY_CAM.T  # the reference camera is level at heading 0
    expect = cam.project(world @ (euler_zyx_to_rotmat(y, 0.0, r) @ R_BODY_CAM))
    assert np.allclose(uv, expect, atol=1e-6)
    assert np.all(uv[:, 0] > b[:, 0])  # turned left: the skyline moves right in the image
    assert reference_in_view({"boundary": [], "yaw_rad": 0.0}, 0, 0, 0, 320, 240, fovy) is None
