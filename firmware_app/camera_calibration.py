"""The camera's intrinsics and lens distortion, from a calibration file.

Two formats are read, the two that calibration tools write:
- OpenCV's `cv2.FileStorage` YAML (`%YAML:1.0`, `!!opencv-matrix` nodes): `image_width`,
  `image_height`, `camera_matrix`, `distortion_coefficients` (the names of OpenCV's
  `calibration.cpp` sample and of most calibration scripts);
- ROS's `camera_info` YAML (camera_calibration_parsers): `image_width`, `image_height`,
  `camera_name`, `camera_matrix: {rows, cols, data}`, `distortion_model` (`plumb_bob` or
  `rational_polynomial`), `distortion_coefficients: {rows, cols, data}`.

The distortion is OpenCV's model (k1, k2, p1, p2[, k3[, k4, k5, k6]]). The cues never
undistort the image (20 ms a frame on this CPU): the skyline's boundary points and the
flow's corners are undistorted instead, to the pinhole image of the same K
(`undistort_points`), where the thesis's line geometry holds.

A file that cannot be read, that lacks a field, whose matrices have the wrong size or
implausible values, or that is for another resolution than the camera's raises
`CalibrationError` (a configuration error: exit code 2 at the command line).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from firmware_app.estimation.geometry import PinholeCamera

DIST_SIZES = (4, 5, 8)  # OpenCV's plumb_bob (4, 5) and rational (8) models


class CalibrationError(ValueError):
    """A camera calibration file that cannot be used; says which file and why."""

    def __init__(self, path, problem: str) -> None:
        super().__init__(f"{path}: {problem}")
        self.path = str(path)
        self.problem = problem


@dataclass(frozen=True, slots=True)
class CameraCalibration(PinholeCamera):
    """A pinhole camera (its K, at the calibrated resolution) and the lens's distortion."""

    dist: tuple[float, ...] = ()  # OpenCV order: k1, k2, p1, p2[, k3[, k4, k5, k6]]
    name: str = ""
    source: str = ""

    @property
    def distorted(self) -> bool:
        return any(d != 0.0 for d in self.dist)

    def camera(self, width: int | None = None, height: int | None = None) -> PinholeCamera:
        """The pinhole camera of the undistorted points, at the calibration's resolution or
        at a scaled one of the same aspect (a frame the driver downscaled)."""
        cam = PinholeCamera(self.width, self.height, self.fx, self.fy, self.cx, self.cy)
        w, h = width or self.width, height or self.height
        if (w, h) == (self.width, self.height):
            return cam
        self.check_size(w, h)
        return cam.scaled(w, h)

    def check_size(self, width: int, height: int) -> None:
        """Raise unless frames of width × height are this calibration's resolution or a
        uniform scaling of it (the same lens, binned or downscaled)."""
        if (width, height) == (self.width, self.height):
            return
        sx, sy = width / self.width, height / self.height
        if abs(sx - sy) > 0.5 / min(width, height):
            raise CalibrationError(
                self.source or "calibration",
                f"calibrated for {self.width}x{self.height}, the camera gives "
                f"{width}x{height} (another resolution; recalibrate at this one)",
            )

    def undistort_points(self, uv: np.ndarray, width: int, height: int) -> np.ndarray:
        """Pixels (N, 2) of a width × height frame → where the pinhole camera
        `camera(width, height)` sees the same rays. Points whose undistortion does not
        converge come back as NaN."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        if not self.distorted or len(uv) == 0:
            return uv.copy()
        import cv2

        cam = self.camera(width, height)
        K = cam.K
        d = np.asarray(self.dist, float)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-6)
        src = uv.reshape(-1, 1, 2)
        if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4 (JetPack's)
            out = cv2.undistortPointsIter(src, K, d, None, K, crit)
        else:  # OpenCV 5: the iteration criteria are undistortPoints' own
            out = cv2.undistortPoints(src, K, d, R=None, P=K, criteria=crit)
        out = out.reshape(-1, 2)
        # Check by distorting back: beyond the calibrated field the model folds over.
        rays = np.column_stack(
            [(out[:, 0] - cam.cx) / cam.fx, (out[:, 1] - cam.cy) / cam.fy, np.ones(len(out))]
        )
        back, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, d)
        bad = np.linalg.norm(back.reshape(-1, 2) - uv, axis=1) > 0.05
        out[bad] = np.nan
        return out

    def distort_points(self, uv_ideal: np.ndarray, width: int, height: int) -> np.ndarray:
        """The inverse: pinhole pixels → the lens's pixels (the simulator's lens)."""
        uv = np.asarray(uv_ideal, dtype=float).reshape(-1, 2)
        if not self.distorted or len(uv) == 0:
            return uv.copy()
        import cv2

        cam = self.camera(width, height)
        rays = np.column_stack(
            [(uv[:, 0] - cam.cx) / cam.fx, (uv[:, 1] - cam.cy) / cam.fy, np.ones(len(uv))]
        )
        out, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), cam.K, np.asarray(self.dist))
        return out.reshape(-1, 2)

    def summary(self) -> str:
        d = " ".join(f"{x:+.4g}" for x in self.dist)
        return (
            f"{self.width}x{self.height} fx {self.fx:.2f} fy {self.fy:.2f} "
            f"cx {self.cx:.2f} cy {self.cy:.2f} dist [{d}]"
            + (f" ({self.name})" if self.name else "")
        )


def load_calibration(path, size: tuple[int, int] | None = None) -> CameraCalibration:
    """Read an OpenCV or ROS calibration YAML; `size`: the camera's (width, height),
    checked against the file's."""
    p = Path(path)
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise CalibrationError(p, f"cannot read: {e}") from None
    data = _parse_yaml(p, text)
    if not isinstance(data, dict):
        raise CalibrationError(p, "not a YAML mapping of calibration fields")
    w = _int_field(p, data, "image_width")
    h = _int_field(p, data, "image_height")
    K = _matrix(p, data, "camera_matrix", (3, 3))
    dist_node = data.get("distortion_coefficients")
    if dist_node is None:
        raise CalibrationError(p, "no distortion_coefficients (write zeros for none)")
    dist = _matrix(p, data, "distortion_coefficients", None).ravel()
    model = data.get("distortion_model", "plumb_bob")
    if model not in ("plumb_bob", "rational_polynomial"):
        raise CalibrationError(
            p, f"distortion_model {model!r}: only plumb_bob and rational_polynomial are read"
        )
    if dist.size not in DIST_SIZES:
        raise CalibrationError(
            p,
            f"distortion_coefficients has {dist.size} values; OpenCV's model has "
            f"{', '.join(map(str, DIST_SIZES))}",
        )
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    problems = []
    if not np.all(np.isfinite(K)) or not np.all(np.isfinite(dist)):
        problems.append("non-finite values")
    if K[0, 1] != 0 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        problems.append("camera_matrix is not [[fx 0 cx] [0 fy cy] [0 0 1]]")
    if not (fx > 0 and fy > 0) or not (0.2 < fx / fy < 5.0):
        problems.append(f"implausible focal lengths fx {fx} fy {fy}")
    if not (0 <= cx < w and 0 <= cy < h):
        problems.append(f"principal point ({cx}, {cy}) outside the {w}x{h} image")
    if np.any(np.abs(dist) > 100):
        problems.append("distortion coefficients beyond any lens (|k| > 100)")
    if problems:
        raise CalibrationError(p, "; ".join(problems))
    name = data.get("camera_name", "")
    cal = CameraCalibration(
        w, h, fx, fy, cx, cy, tuple(float(x) for x in dist), str(name or ""), str(p)
    )
    if size is not None:
        cal.check_size(*size)
    return cal


def _parse_yaml(p: Path, text: str):
    import yaml

    class _Loader(yaml.SafeLoader):
        pass

    def opencv_matrix(loader, node):
        m = loader.construct_mapping(node, deep=True)
        return {"rows": m.get("rows"), "cols": m.get("cols"), "data": m.get("data")}

    _Loader.add_constructor("tag:yaml.org,2002:opencv-matrix", opencv_matrix)
    # OpenCV writes "%YAML:1.0", which YAML itself spells "%YAML 1.0" (and PyYAML reads
    # only 1.1): the directive line is dropped.
    lines = text.splitlines()
    if lines and lines[0].startswith("%YAML"):
        lines = lines[1:]
    try:
        return yaml.load("\n".join(lines), Loader=_Loader)
    except yaml.YAMLError as e:
        msg = " ".join(str(e).split())
        raise CalibrationError(p, f"not valid YAML: {msg}") from None


def _int_field(p: Path, data: dict, key: str) -> int:
    v = data.get(key)
    if isinstance(v, bool) or not isinstance(v, int) or not (16 <= v <= 20000):
        raise CalibrationError(p, f"{key} missing or not a plausible pixel count ({v!r})")
    return v


def _matrix(p: Path, data: dict, key: str, shape: tuple[int, int] | None) -> np.ndarray:
    node = data.get(key)
    if not isinstance(node, dict) or not {"rows", "cols", "data"} <= set(node):
        raise CalibrationError(p, f"{key} missing or not a {{rows, cols, data}} matrix")
    rows, cols, values = node["rows"], node["cols"], node["data"]
    if not (isinstance(rows, int) and isinstance(cols, int)) or not isinstance(values, list):
        raise CalibrationError(p, f"{key}: rows/cols must be integers and data a list")
    if len(values) != rows * cols:
        raise CalibrationError(p, f"{key}: {len(values)} values for {rows}x{cols}")
    if shape is not None and (rows, cols) != shape:
        raise CalibrationError(p, f"{key} is {rows}x{cols}, not {shape[0]}x{shape[1]}")
    try:
        m = np.array([float(x) for x in values]).reshape(rows, cols)
    except (TypeError, ValueError):
        raise CalibrationError(p, f"{key}: data holds non-numbers") from None
    if not all(math.isfinite(x) for x in m.ravel()):
        raise CalibrationError(p, f"{key}: non-finite values")
    return m


def save_calibration(cal: CameraCalibration, path) -> None:
    """Write `cal` as OpenCV FileStorage YAML (what `load_calibration` reads back)."""
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    try:
        fs.write("image_width", cal.width)
        fs.write("image_height", cal.height)
        fs.write("camera_matrix", cal.K)
        fs.write("distortion_coefficients", np.asarray(cal.dist, float).reshape(1, -1))
        if cal.name:
            fs.write("camera_name", cal.name)
    finally:
        fs.release()
