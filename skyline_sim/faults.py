"""Timed fault injection for HIL scenarios (`[[faults]] t_s, kind, duration_s, ...`).

Faults act in the emulated devices, where they happen in reality: a silent chip NACKs,
a reset chip goes quiet for 650 ms and comes back in CONFIG mode, a bad cable corrupts
CRCs, a drop of water blurs part of the lens. Three happen inside the firmware process and
are injected there, as PX4's `failure` command does: the segmenter raising (an ONNX Runtime
error), the disk filling (the log file's writes fail with ENOSPC) and the MAVLink link
going silent (the transport drops everything both ways). The firmware's responses are in
docs/faults.md; skyline_sim/fault_suite.py runs each fault and measures the recovery.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from firmware_app.drivers.dynamixel import HW_ERR_OVERLOAD
from skyline_sim.scenario import Fault, ScenarioError


@dataclass(frozen=True)
class FaultKind:
    doc: str
    keys: tuple[str, ...] = ()


FAULT_KINDS: dict[str, FaultKind] = {
    "imu_silent": FaultKind("BNO055 stops answering on the bus"),
    "imu_stuck": FaultKind("BNO055 data registers freeze"),
    "imu_garbage": FaultKind("BNO055 returns random bytes"),
    "imu_reset": FaultKind("BNO055 resets (650 ms silent, then CONFIG mode)"),
    "imu_gyro_bias": FaultKind("gyro bias step (deg_s, default 2 deg/s)", ("deg_s",)),
    "i2c_errors": FaultKind("every I2C transfer NACKs (OSError)"),
    "baro_silent": FaultKind("BMP280 stops answering"),
    "baro_spike": FaultKind("pressure offset (pa, default 500 Pa)", ("pa",)),
    "camera_blackout": FaultKind("frames are black"),
    "camera_frozen": FaultKind("the same frame repeats"),
    "camera_overexposed": FaultKind(
        "the sun blinds the sensor (exposure x gain, default 8)", ("gain",)
    ),
    "camera_occlusion": FaultKind(
        "a water drop on the lens (u, v, r in frame units)", ("u", "v", "r")
    ),
    "imu_accel_saturation": FaultKind(
        "vibration saturates the accelerometer (rms_m_s2, default 60; range is 4 g)", ("rms_m_s2",)
    ),
    "segmenter_error": FaultKind("the segmenter raises on every frame (ONNX Runtime error)"),
    "disk_full": FaultKind("every flight-log write fails with ENOSPC"),
    "mavlink_loss": FaultKind("the MAVLink link drops everything, both ways"),
    "servo_unplugged": FaultKind("servo (axis 0 roll, 1 pitch) disappears from the bus", ("axis",)),
    "servo_overload": FaultKind("servo raises Overload; Shutdown turns its torque off", ("axis",)),
    "servo_crc": FaultKind("servo status packets arrive with bad CRCs", ("axis",)),
    "servo_timeout": FaultKind("servo does not answer (timeouts)", ("axis",)),
}


def validate_faults(faults: tuple[Fault, ...], where: str) -> None:
    for f in faults:
        kind = FAULT_KINDS.get(f.kind)
        if kind is None:
            raise ScenarioError(
                f"{where}: unknown fault kind {f.kind!r} (known: {', '.join(FAULT_KINDS)})"
            )
        extra = {k for k, _ in f.params} - set(kind.keys)
        if extra:
            raise ScenarioError(f"{where}: fault {f.kind!r} takes no {sorted(extra)}")
        if f.t_s < 0 or f.duration_s < 0 or not math.isfinite(f.t_s + f.duration_s):
            raise ScenarioError(f"{where}: fault {f.kind!r} needs t_s, duration_s >= 0")


class FaultInjector:
    def __init__(self, world: Any, faults: tuple[Fault, ...]) -> None:
        validate_faults(faults, world.scenario.source or world.scenario.name)
        self.world = world
        self.faults = faults
        self._active = [False] * len(faults)
        self._done = [False] * len(faults)
        self.log: list[tuple[int, str, str]] = []  # (t_ns, kind, "start"|"end")
        self.app: Any = None  # the firmware, for the in-process faults (attach_app)
        self._saved: dict[str, Any] = {}

    def attach_app(self, app: Any) -> None:
        self.app = app

    def update(self, t_ns: int) -> None:
        t = t_ns * 1e-9
        for i, f in enumerate(self.faults):
            if self._done[i]:
                continue
            if not self._active[i] and t >= f.t_s:
                self._active[i] = True
                self._apply(f, True, t_ns)
                self.log.append((t_ns, f.kind, "start"))
                if f.duration_s == 0 and f.kind in ("imu_reset", "servo_overload", "imu_gyro_bias"):
                    self._done[i] = True  # one-shot or persistent
            elif self._active[i] and t >= f.t_s + f.duration_s:
                self._apply(f, False, t_ns)
                self._active[i] = False
                self._done[i] = True
                self.log.append((t_ns, f.kind, "end"))

    def _apply(self, f: Fault, on: bool, t_ns: int) -> None:
        w = self.world
        p = dict(f.params)
        axis = int(p.get("axis", 1))
        k = f.kind
        if k == "imu_silent":
            w.bno.silent = on
        elif k == "imu_stuck":
            w.bno.stuck = on
        elif k == "imu_garbage":
            w.bno.garbage = on
        elif k == "imu_reset" and on:
            w.bno.reset(t_ns)
        elif k == "imu_gyro_bias":
            w.bno.gyro_bias_step = np.full(3, math.radians(float(p.get("deg_s", 2.0)))) * on
        elif k == "i2c_errors":
            w.i2c.fail_reads = 10**9 if on else 0
        elif k == "baro_silent":
            w.bmp.silent = on
        elif k == "baro_spike":
            w.bmp.spike_pa = float(p.get("pa", 500.0)) if on else 0.0
        elif k == "camera_blackout" and w.camera is not None:
            w.camera.blackout = on
        elif k == "camera_frozen" and w.camera is not None:
            w.camera.frozen = on
        elif k == "servo_unplugged":
            w.servos[axis].unplugged = on
        elif k == "servo_overload" and on:
            w.servos[axis].hardware_error(HW_ERR_OVERLOAD)
        elif k == "servo_crc":
            w.servos[axis].corrupt_next = 10**9 if on else 0
        elif k == "servo_timeout":
            w.servos[axis].drop_next = 10**9 if on else 0
        elif k == "camera_overexposed" and w.camera is not None:
            w.camera.overexpose = float(p.get("gain", 8.0)) if on else 1.0
        elif k == "camera_occlusion" and w.camera is not None:
            drop = (float(p.get("u", 0.35)), float(p.get("v", 0.45)), float(p.get("r", 0.3)))
            w.camera.drop = drop if on else None
        elif k == "imu_accel_saturation":
            w.bno.shake_m_s2 = float(p.get("rms_m_s2", 60.0)) if on else 0.0
        elif k in ("segmenter_error", "disk_full", "mavlink_loss"):
            self._in_process(k, on)

    def _in_process(self, k: str, on: bool) -> None:
        app = self.app
        if app is None:
            raise ScenarioError(f"fault {k!r} needs the firmware attached (attach_app)")
        if k == "segmenter_error" and app.vision is not None:
            seg = app.vision.backend.pipeline.seg
            if on:
                self._saved[k] = seg.segment

                def _raise(frame: Any) -> Any:
                    raise RuntimeError(
                        "[ONNXRuntimeError] : 6 : RUNTIME_EXCEPTION : injected fault"
                    )

                seg.segment = _raise
            elif k in self._saved:
                seg.segment = self._saved.pop(k)
        elif k == "disk_full" and app.log is not None:
            import errno

            app.log._file.fail_errno = errno.ENOSPC if on else None
        elif k == "mavlink_loss" and app.mavlink is not None:
            tr = app.mavlink.link
            if on:
                self._saved[k] = (tr.read, tr.write)
                tr.read = lambda max_bytes: b""
                tr.write = lambda data: None
            elif k in self._saved:
                tr.read, tr.write = self._saved.pop(k)
