"""Camera calibration files (OpenCV and ROS YAML): reading, refusing, and the skyline's
line through a distorting lens with and without them."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from firmware_app.camera_calibration import (
    CalibrationError,
    CameraCalibration,
    load_calibration,
    save_calibration,
)

ROS = """\
image_width: 640
image_height: 480
camera_name: wide
camera_matrix:
  rows: 3
  cols: 3
  data: [{fx}, 0, 322.5, 0, {fy}, 236.0, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: {n}
  data: [{dist}]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
"""
# a typical wide lens (a Raspberry Pi camera with a 120° M12 lens is about this)
DIST = (-0.30, 0.09, 0.0008, -0.0006, -0.012)


def _ros(tmp_path: Path, name="cam.yaml", fx=540.0, fy=541.0, dist=DIST, **repl) -> Path:
    text = ROS.format(fx=fx, fy=fy, n=len(dist), dist=", ".join(map(str, dist)))
    for a, b in repl.items():
        text = text.replace(a, b)
    p = tmp_path / name
    p.write_text(text)
    return p


def test_ros_and_opencv_files_read_the_same_and_round_trip(tmp_path):
    ros = load_calibration(_ros(tmp_path))
    assert (ros.width, ros.height, ros.fx, ros.fy, ros.cx, ros.cy) == (
        640, 480, 540.0, 541.0, 322.5, 236.0
    )  # fmt: skip
    assert ros.dist == DIST and ros.name == "wide"
    out = tmp_path / "opencv.yaml"
    save_calibration(ros, out)  # cv2.FileStorage: "%YAML", !!opencv-matrix nodes
    assert "opencv-matrix" in out.read_text()
    back = load_calibration(out)
    for f in ("width", "height", "fx", "fy", "cx", "cy", "dist", "name"):
        assert getattr(back, f) == pytest.approx(getattr(ros, f)) if f != "name" else True
    assert back.name == "wide"


@pytest.mark.parametrize(
    "change, words",
    [
        ({"image_width: 640": "image_width: wide"}, "image_width"),
        ({"camera_matrix:": "camera_matrx:"}, "camera_matrix missing"),
        ({"  data: [540.0, 0,": "  data: [540.0,"}, "8 values for 3x3"),
        ({"distortion_model: plumb_bob": "distortion_model: fisheye"}, "fisheye"),
        ({"322.5": "900.5"}, "principal point"),
        ({"541.0": "-541.0"}, "implausible focal"),
        ({"  data: [540.0, 0,": "  data: [540.0, nope,"}, "non-numbers"),
        ({"image_height: 480\n": "image_height: 480\n  bad indent: ["}, "not valid YAML"),
    ],
)
def test_a_malformed_file_says_what_is_wrong(tmp_path, change, words):
    with pytest.raises(CalibrationError) as e:
        load_calibration(_ros(tmp_path, **change))
    assert words in str(e.value) and "cam.yaml" in str(e.value)


def test_wrong_distortion_size_empty_and_missing_files(tmp_path):
    with pytest.raises(CalibrationError, match="3 values"):
        load_calibration(_ros(tmp_path, dist=(0.1, 0.0, 0.0)))
    (tmp_path / "empty.yaml").write_text("")
    with pytest.raises(CalibrationError, match="not a YAML mapping"):
        load_calibration(tmp_path / "empty.yaml")
    with pytest.raises(CalibrationError, match="cannot read"):
        load_calibration(tmp_path / "none.yaml")
    (tmp_path / "bin.yaml").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(CalibrationError):
        load_calibration(tmp_path / "bin.yaml")


def test_another_resolution_is_refused_a_scaled_one_is_used(tmp_path):
    cal = load_calibration(_ros(tmp_path), (640, 480))
    with pytest.raises(CalibrationError, match="another resolution"):
        load_calibration(_ros(tmp_path), (1280, 720))
    with pytest.raises(CalibrationError, match="another resolution"):
        cal.camera(640, 360)
    half = cal.camera(320, 240)
    assert half.fx == pytest.approx(270.0) and half.cx == pytest.approx(161.0)


def test_undistortion_inverts_the_lens():
    cal = CameraCalibration(640, 480, 540.0, 541.0, 322.5, 236.0, DIST)
    rng = np.random.default_rng(0)
    ideal = rng.uniform([20, 20], [620, 460], (200, 2))
    lens = cal.distort_points(ideal, 640, 480)
    assert np.max(np.linalg.norm(lens - ideal, axis=1)) > 20  # a wide lens bends far
    back = cal.undistort_points(lens, 640, 480)
    assert np.max(np.linalg.norm(back - ideal, axis=1)) < 1e-3


def _horizon_through_lens(cal: CameraCalibration, roll: float, pitch: float) -> np.ndarray:
    """The sky probability of a sea horizon (far, so the true horizon) seen by a camera at
    (roll, pitch) through the lens: each lens pixel is sky where its undistorted ray
    points above the horizontal. Camera axes: OpenCV (x right, y down, z forward)."""
    from firmware_app.estimation.geometry import R_BODY_CAM, euler_zyx_to_rotmat

    cam = cal.camera()
    v, u = np.mgrid[0 : cal.height, 0 : cal.width].astype(float)
    lens = np.column_stack([u.ravel(), v.ravel()])
    ideal = cal.undistort_points(lens, cal.width, cal.height)
    rays = np.column_stack(
        [(ideal[:, 0] - cam.cx) / cam.fx, (ideal[:, 1] - cam.cy) / cam.fy, np.ones(len(ideal))]
    )
    up = (rays @ (euler_zyx_to_rotmat(0.0, pitch, roll) @ R_BODY_CAM).T)[:, 2]
    up = up / np.linalg.norm(rays, axis=1)
    # a soft edge half a pixel wide, so the boundary is sub-pixel
    prob = 1.0 / (1.0 + np.exp(-up * cam.fy / 0.5))
    return prob.reshape(cal.height, cal.width).astype(np.float32)


def test_the_skyline_line_is_a_pinholes_only_once_its_points_are_undistorted():
    """A horizon 8° above the image centre (pitch −8°), rolled 5°, through the wide lens:
    the boundary is a curve. Fitted as it is, the line's angles are off by a quarter of a
    degree; with the calibration's point undistortion by hundredths of one."""
    from firmware_app.estimation.skyline import SkylineTracker

    cal = CameraCalibration(640, 480, 540.0, 541.0, 322.5, 236.0, DIST)
    roll, pitch = math.radians(5.0), math.radians(-8.0)
    prob = _horizon_through_lens(cal, roll, pitch)
    rng = np.random.default_rng(0)
    cam = cal.camera()

    def angles(undistort):
        trk = SkylineTracker(cam, undistort=undistort)
        fit = trk.fit(0, prob, None, rng)
        assert fit is not None
        return fit.angles(cam)

    und = angles(cal.undistort_points)
    raw = angles(None)
    # the reference: the same fit on the same view through an ideal pinhole lens
    ideal_cal = CameraCalibration(640, 480, 540.0, 541.0, 322.5, 236.0, (0.0,) * 5)
    ref = SkylineTracker(cam).fit(0, _horizon_through_lens(ideal_cal, roll, pitch), None, rng)
    truth = ref.angles(cam)
    err_und = max(abs(und[0] - truth[0]), abs(und[1] - truth[1]))
    err_raw = max(abs(raw[0] - truth[0]), abs(raw[1] - truth[1]))
    assert err_und < math.radians(0.03)
    assert err_raw > math.radians(0.2)
    raw_deg, und_deg = math.degrees(err_raw), math.degrees(err_und)
    print(f"line error: {raw_deg:.2f} deg raw, {und_deg:.3f} undistorted")


def test_the_command_line_checks_a_file_and_exits_2_on_a_bad_one(tmp_path, capsys):
    from firmware_app.cli import main

    good = _ros(tmp_path)
    assert main(["calibrate", "camera", str(good), "--size", "320x240"]) == 0
    assert "fx 540.00" in capsys.readouterr().out
    assert main(["calibrate", "camera", str(good), "--size", "1280x720"]) == 2
    assert "another resolution" in capsys.readouterr().err
    bad = _ros(tmp_path, "bad.yaml", **{"cols: 3\n  data: [540.0": "cols: 4\n  data: [540.0"})
    assert main(["calibrate", "camera", str(bad)]) == 2
    assert "bad.yaml" in capsys.readouterr().err
    # the same file named in the board's configuration stops `run` before any device
    cfg = tmp_path / "gimbal.toml"
    cfg.write_text('[board]\ncamera_calibration = "bad.yaml"\n')
    assert main(["run", "--board", "hw", "--params", str(cfg), "--duration", "1"]) == 2
    assert "bad.yaml" in capsys.readouterr().err
