"""The calibration procedures a gimbal is set up with, run in the loop on command.

- the boot gyro calibration's servo hold (estimation/gyro_cal.py does the measuring);
- level (estimation/level_cal.py): the IMU's tilt on the camera → AHRS_TRIM_X/Y, and
  CAM_REF_IMU = 1: with the IMU's level now the camera's, the skyline's first reference
  takes the IMU's attitude instead of assuming the camera level when it is taken.

Started by a `calibrate` command (firmware_app/cli.py: the run ends with the procedure)
or over MAVLink (MAV_CMD_PREFLIGHT_CALIBRATION, telemetry/gimbal_device.py: the loop goes
on). While one runs the servos hold neutral and GIMBAL_DEVICE_ATTITUDE_STATUS carries
CALIBRATION_RUNNING. Each result is applied to the parameters, saved to the parameter
file when there is one, written to the log (`/calibration`), said in a status event
(STATUSTEXT) and kept in `results` for the command that asked.
"""

from __future__ import annotations

import math

from firmware_app.events import Severity


class Procedures:
    def __init__(self, app) -> None:
        self.app = app
        self.results: list[dict] = []
        self.stop_after = False  # the run ends when the procedure in progress does
        self._boot_hold_over = False

    def holding(self, t_ns: int, start_ns: int | None) -> bool:
        """Servos held at neutral: for a level calibration, or for the boot gyro
        calibration (gyro_cal.py) until it ends, GCAL_HOLD_S passes or the base is seen to
        move (then the start was not still: AppStatus.moving_start)."""
        app = self.app
        if app.imu.level is not None:
            return True
        cal = app.imu.gyro_cal
        if self._boot_hold_over or cal.done or cal.failed or start_ns is None:
            return False
        moved = cal.last_restart_ns is not None and cal.last_restart_ns - start_ns > 3e8
        app.status.moving_start = app.status.moving_start or moved
        if moved or t_ns - start_ns >= cal.params.hold_s * 1e9:
            self._boot_hold_over = True
            if moved:
                app.emit(
                    "calibration",
                    Severity.WARNING,
                    "gyro calibration: the base is moving; stabilising without it",
                )
            return False
        return True

    def start_level(self, source: str) -> bool:
        """Start a level calibration; False while one runs."""
        if not self.app.imu.start_level():
            return False
        self.app.emit(
            "calibration",
            Severity.INFO,
            f"level calibration started ({source}): hold the camera level and still",
        )
        return True

    def poll(self) -> None:
        """After the IMU task: finish a procedure that has its result."""
        res = self.app.imu.take_level_result()
        if res is not None:
            self._finish_level(res)

    def _finish_level(self, res) -> None:
        app = self.app
        rec = {
            "procedure": "level",
            "ok": res.ok,
            "trim_x_rad": res.trim_x,
            "trim_y_rad": res.trim_y,
            "reason": res.reason,
            "saved_to": None,
        }
        if res.ok:
            t = app._tick_t_ns
            # The IMU's level is now the camera's: the skyline's first reference takes
            # it (CAM_REF_IMU) instead of assuming the camera level at that moment.
            sets = (("AHRS_TRIM_X", float(res.trim_x)), ("AHRS_TRIM_Y", float(res.trim_y)),
                    ("CAM_REF_IMU", 1))  # fmt: skip
            for name, v in sets:
                ev = app.params.set_now(name, v, "calibration", t)
                if app.log is not None:
                    app.log.write_param_event(ev)
            app._refresh_params()
            text = (
                f"level calibration: trim roll {math.degrees(res.trim_x):+.3f} deg, "
                f"pitch {math.degrees(res.trim_y):+.3f} deg (AHRS_TRIM_X/Y)"
            )
            try:
                rec["saved_to"] = app.save_params()
            except Exception as e:  # a read-only or full disk: the trim holds until reboot
                app.emit("calibration", Severity.ERROR, f"{text}; NOT saved: {e}")
            else:
                where = rec["saved_to"]
                text += f", saved to {where}" if where else ", not saved (no parameter file)"
                app.emit("calibration", Severity.INFO, text)
        else:
            app.emit("calibration", Severity.WARNING, f"level calibration failed: {res.reason}")
        if app.log is not None:
            app.log.write_json("/calibration", "CalibrationResult", rec, app._tick_t_ns)
        self.results.append(rec)
        if self.stop_after:
            app.stop_requested = True


PROCEDURES = ("level",)


def start_procedure(app, name: str) -> None:
    """A `calibrate` command's procedure, from the first tick; the run ends with it."""
    if name not in PROCEDURES:
        raise ValueError(f"no calibration procedure {name!r} (known: {', '.join(PROCEDURES)})")
    app.procedures.stop_after = True
    app.procedures.start_level("command line")
