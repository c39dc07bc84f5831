"""Camera emulator: MuJoCo's renderer plus what a small CMOS camera adds.

- intrinsics from the MJCF camera's fovy (square pixels, centred principal point);
- auto-exposure towards a mean-luminance target, with over-exposure (bloom and clipping)
  when the sun is in view;
- shot and read noise (σ_read = 2 DN, shot ∝ √signal);
- motion blur: linear blur from the camera's angular rate × exposure time (roll about the
  optical axis approximated by a rotational average);
- frames are stamped at mid-exposure (the physics state they are rendered from).
It offers OpenCV's VideoCapture interface (`read() -> (ok, bgr)`), so the real
`OpenCvCamera` driver runs on top of it, plus `capture_time_ns()`.
"""

from __future__ import annotations

import math

import numpy as np

from firmware_app.estimation.geometry import R_BODY_CAM, PinholeCamera, quat_to_rotmat


class CameraEmulator:
    def __init__(
        self,
        model,
        data,
        width: int,
        height: int,
        rng: np.random.Generator,
        exposure_s: float = 0.008,
        sun_dir_world: np.ndarray | None = None,
        haze: float = 0.3,
    ) -> None:
        import mujoco

        self.mj = mujoco
        self.model, self.data = model, data
        self.width, self.height = width, height
        self.rng = rng
        self.exposure_s = exposure_s
        self.renderer = mujoco.Renderer(model, height, width)
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_FOG] = haze > 0
        self.cam_id = model.camera("cam").id
        fovy = math.radians(float(model.cam_fovy[self.cam_id]))
        self.intrinsics = PinholeCamera.from_fovy(fovy, width, height)
        self.sun_dir = sun_dir_world
        self.gain = 1.0
        self._pending: tuple[int, np.ndarray] | None = None
        self.frames = 0
        # fault state
        self.blackout = False
        self.frozen = False
        self._last_img: np.ndarray | None = None
        self.overexpose = 1.0  # exposure multiplier (fault: the sun blinds the sensor)
        self.drop: tuple[float, float, float] | None = None  # water drop (u, v, r) in frame units
        self._seg = None
        # --oracle-masks: the ground-truth mask of every captured frame, by capture time.
        self.keep_masks = False
        self._masks: dict[int, np.ndarray] = {}

    def capture(self, t_ns: int, cam_quat: np.ndarray, gyro_rad_s: np.ndarray) -> None:
        """Render a frame of the current physics state; it becomes readable via read()."""
        if self.frozen and self._last_img is not None:
            self._pending = (t_ns, self._last_img)  # a stalled driver: the old buffer again
            return
        self.renderer.update_scene(self.data, camera=self.cam_id)
        rgb = self.renderer.render().astype(np.float32) / 255.0
        rgb = self._sun(rgb, cam_quat)
        rgb = self._blur(rgb, gyro_rad_s)
        # Auto-exposure: a slow loop on the mean luminance, as camera ISPs do.
        lum = float(rgb.mean())
        if lum > 1e-3:
            self.gain = float(np.clip(self.gain * (0.45 / (lum * self.gain)) ** 0.2, 0.5, 2.0))
        rgb = rgb * self.gain * self.overexpose
        if self.drop is not None:
            rgb = self._water_drop(rgb)
        sig = np.clip(rgb, 0, 1) * 255.0
        noise = self.rng.standard_normal(sig.shape, dtype=np.float32)
        sig = sig + noise * np.sqrt(4.0 + 0.05 * sig)
        img = np.clip(sig, 0, 255).astype(np.uint8)
        if self.blackout:
            img = np.zeros_like(img)
        self._pending = (t_ns, img)
        self._last_img = img
        self.frames += 1
        if self.keep_masks:
            self._masks[t_ns] = self.sky_mask()
            while len(self._masks) > 64:
                self._masks.pop(next(iter(self._masks)))

    def _water_drop(self, rgb: np.ndarray) -> np.ndarray:
        """A drop on the lens: far out of focus, it shows a heavily blurred, slightly
        brighter patch of what lies behind it, with a soft edge."""
        import cv2

        h, w = rgb.shape[:2]
        u, v, r = self.drop
        k = int(max(h, w) * 0.15) | 1
        blurred = cv2.GaussianBlur(rgb, (k, k), 0) * 1.15 + 0.05
        yy, xx = np.mgrid[0:h, 0:w]
        d = np.hypot(xx - u * w, yy - v * h) / (r * h)
        alpha = np.clip((1.0 - d) / 0.15, 0.0, 1.0)[..., None].astype(np.float32)
        return rgb * (1 - alpha) + blurred * alpha

    def _sun(self, rgb: np.ndarray, cam_quat: np.ndarray) -> np.ndarray:
        if self.sun_dir is None:
            return rgb
        R_wc = quat_to_rotmat(cam_quat) @ R_BODY_CAM
        s_cam = R_wc.T @ self.sun_dir
        if s_cam[2] <= 0.05:
            return rgb
        uv = self.intrinsics.project(s_cam[None, :])[0]
        h, w = rgb.shape[:2]
        if not (-0.2 * w < uv[0] < 1.2 * w and -0.2 * h < uv[1] < 1.2 * h):
            return rgb
        yy, xx = np.mgrid[0:h, 0:w]
        r = np.hypot(xx - uv[0], yy - uv[1]) / max(h, w)
        bloom = 1.6 * np.exp(-r / 0.08) + 0.25 * np.exp(-r / 0.5)  # sensor bloom + flare
        return rgb + bloom[..., None].astype(np.float32)

    def _blur(self, rgb: np.ndarray, gyro_rad_s: np.ndarray) -> np.ndarray:
        import cv2

        w_cam = R_BODY_CAM.T @ np.asarray(gyro_rad_s)  # angular rate in the camera frame
        f = self.intrinsics.fx
        t = self.exposure_s
        # Rotation about camera x (tilt) moves the image along v; about y (pan) along u.
        du, dv = -f * w_cam[1] * t, f * w_cam[0] * t
        if math.hypot(du, dv) >= 2.0:
            k = self._line_kernel(float(np.clip(du, -25, 25)), float(np.clip(dv, -25, 25)))
            rgb = cv2.filter2D(rgb, -1, k, borderType=cv2.BORDER_REPLICATE)
        roll_blur = abs(w_cam[2]) * t  # rad swept about the optical axis
        if roll_blur * 0.5 * math.hypot(self.width, self.height) >= 1.5:
            ang = math.degrees(roll_blur) / 2.0
            cx, cy = (self.width - 1) / 2.0, (self.height - 1) / 2.0
            acc = rgb.copy()
            for a in (-ang, ang):
                m = cv2.getRotationMatrix2D((cx, cy), a, 1.0)
                acc += cv2.warpAffine(
                    rgb, m, (self.width, self.height), borderMode=cv2.BORDER_REPLICATE
                )
            rgb = acc / 3.0
        return rgb

    @staticmethod
    def _line_kernel(du: float, dv: float) -> np.ndarray:
        L = max(abs(du), abs(dv))
        n = int(math.ceil(L)) | 1
        k = np.zeros((n, n), np.float32)
        c = n // 2
        steps = max(2 * n, 2)
        for i in range(steps):
            a = i / (steps - 1) - 0.5
            x, y = int(round(c + a * du)), int(round(c + a * dv))
            k[min(max(y, 0), n - 1), min(max(x, 0), n - 1)] += 1.0
        return k / k.sum()

    def mask_at(self, t_ns: int) -> np.ndarray | None:
        """The ground-truth sky mask of the frame captured at t_ns (oracle diagnosis)."""
        return self._masks.get(int(t_ns))

    def sky_mask(self) -> np.ndarray:
        """Ground-truth sky mask of the current state: pixels no geometry covers (bool)."""
        r = self.renderer
        r.enable_segmentation_rendering()
        try:
            r.update_scene(self.data, camera=self.cam_id)
            seg = r.render()
        finally:
            r.disable_segmentation_rendering()
        return seg[..., 0] < 0

    # ----- OpenCV VideoCapture look-alike ------------------------------------------------
    def read(self) -> tuple[bool, np.ndarray | None]:
        if self._pending is None:
            return False, None
        self._last_t_ns, img = self._pending
        self._pending = None
        return True, np.ascontiguousarray(img[..., ::-1])  # BGR, as OpenCV gives

    def capture_time_ns(self) -> int:
        return self._last_t_ns

    def isOpened(self) -> bool:  # noqa: N802 (OpenCV API)
        return True

    def release(self) -> None:
        self.renderer.close()
