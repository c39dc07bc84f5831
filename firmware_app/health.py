"""Health: the bits the gimbal reports (records.HEALTH_*), and one event per fault onset
saying what happened and what the gimbal does about it (docs/faults.md lists them all)."""

from __future__ import annotations

from firmware_app.events import Emit, Severity
from firmware_app.records import (
    HEALTH_BARO,
    HEALTH_CAMERA,
    HEALTH_ESTIMATOR,
    HEALTH_IMU,
    HEALTH_LOG,
    HEALTH_SERVO,
    HEALTH_VISION,
)

_HEALTH_NAMES = (
    (HEALTH_IMU, "IMU"),
    (HEALTH_BARO, "BARO"),
    (HEALTH_CAMERA, "CAMERA"),
    (HEALTH_SERVO, "SERVO"),
    (HEALTH_LOG, "LOG"),
    (HEALTH_ESTIMATOR, "ESTIMATOR"),
    (HEALTH_VISION, "VISION"),
)
# Bits that put the gimbal in MAV_STATE_CRITICAL: it cannot stabilise.
CRITICAL = HEALTH_IMU | HEALTH_SERVO | HEALTH_ESTIMATOR


def health_change_text(old: int, new: int) -> str:
    """'+IMU +ESTIMATOR -VISION': the bits raised and cleared."""
    parts = [("+" if new & bit else "-") + name for bit, name in _HEALTH_NAMES if (old ^ new) & bit]
    return " ".join(parts) or "no change"


class HealthMonitor:
    def __init__(self, emit: Emit) -> None:
        self._emit = emit
        self.bits = 0
        self._imu_lost_since: int | None = None
        self._servo_msg_seen: str | None = None
        self._log_error_reported = False

    def evaluate(
        self,
        t: int,
        start_ns: int | None,
        board,
        log,
        imu_ok: bool,
        sys,
        camera,
        seg_reason: str,
        on_fusion: bool,
    ) -> int:
        """The health bits at tick time `t`; `camera` is the app's CameraInput."""
        h = 0
        if not imu_ok:
            h |= HEALTH_IMU | HEALTH_ESTIMATOR
            if self._imu_lost_since is None:
                self._imu_lost_since = t
                st = getattr(board.imu, "stats", None)
                why = ""
                if st is not None and hasattr(st, "io_errors"):
                    why = (
                        f" ({st.io_errors} bus errors, {st.garbage} bad frames, "
                        f"{st.reinits} re-inits)"
                    )
                self._emit(
                    "imu",
                    Severity.CRITICAL,
                    f"IMU: no valid sample for {sys.imu_timeout:.2f} s{why}: "
                    "estimator invalid, servos hold their position",
                )
        elif self._imu_lost_since is not None:
            self._emit(
                "imu", Severity.NOTICE, f"IMU: back after {(t - self._imu_lost_since) * 1e-9:.2f} s"
            )
            self._imu_lost_since = None
        if board.baro is not None and not getattr(board.baro, "healthy", True):
            h |= HEALTH_BARO
        if board.servos is not None and not getattr(board.servos, "healthy", True):
            h |= HEALTH_SERVO
        msg = getattr(board.servos, "fault_message", None)
        if msg is not None and msg != self._servo_msg_seen:
            self._servo_msg_seen = msg
            self._emit("servo", Severity.ERROR, msg)
        if log is not None and not log.ok:
            h |= HEALTH_LOG
            if not self._log_error_reported and log.error:
                self._log_error_reported = True
                self._emit("log", Severity.ERROR, f"{log.error}: logging stopped, the loop goes on")
        elif self._log_error_reported and log is not None and log.ok:
            self._log_error_reported = False
            self._emit("log", Severity.NOTICE, f"flight log resumed in {log.path.name}")
        if board.camera is not None:
            stale = camera.last_frame_ns is None or (
                t - camera.last_frame_ns > sys.cam_timeout * 1e9
            )
            if start_ns is not None and t - start_ns < sys.cam_timeout * 1e9:
                stale = False  # the first frame is on its way
            problem = camera.problem or ("no frames" if stale else "")
            if seg_reason in ("too dark", "saturated", "uniform"):
                problem = problem or f"frames {seg_reason}"
            if problem:
                h |= HEALTH_CAMERA
            if not on_fusion:
                h |= HEALTH_VISION
        return h

    def report(self, h: int) -> None:
        """A change of the bits is one event: WARNING, CRITICAL when it cannot stabilise."""
        if h == self.bits:
            return
        old, self.bits = self.bits, h
        sev = Severity.CRITICAL if h & CRITICAL else Severity.WARNING
        self._emit("health", sev, f"health 0x{old:02X} -> 0x{h:02X}: {health_change_text(old, h)}")
