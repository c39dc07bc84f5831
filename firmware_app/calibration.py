"""The calibration procedures a gimbal is set up with, run in the loop on command.

- the boot gyro calibration's servo hold (estimation/gyro_cal.py does the measuring);
- level (estimation/level_cal.py): the IMU's tilt on the camera → AHRS_TRIM_X/Y, and
  CAM_REF_IMU = 1: with the IMU's level now the camera's, the skyline's first reference
  takes the IMU's attitude instead of assuming the camera level when it is taken;
- imu: the gimbal held still in six positions (estimation/accel_cal.py). Meanwhile the
  BNO055 calibrates itself from the same positions; at the end its calibration profile is
  read (drivers/bno055.py) → BNO_* with BNO_CAL_SET = 1, written back to the chip at every
  boot; and the residual the chip's calibration leaves is fitted → INS_ACCOFFS/ACCSCAL,
  relative to that saved profile. The chip's profile is read at the start and again
  whenever its CALIB_STAT changes, so every position is measured against the chip's
  offsets of that moment (the fit is on the raw-equivalent data).

The BNO055 also recalibrates its gyro by itself when it is still (its CALIB_STAT gyro bits
go to 3), which moves the offset its outputs carry: while the boot gyro calibration is
still averaging, that restarts it.

Started by a `calibrate` command (firmware_app/cli.py: the run ends with the procedure)
or over MAVLink (MAV_CMD_PREFLIGHT_CALIBRATION, telemetry/gimbal_device.py: the loop goes
on). While one runs the servos hold neutral and GIMBAL_DEVICE_ATTITUDE_STATUS carries
CALIBRATION_RUNNING. Each result is applied to the parameters, saved to the parameter
file when there is one, written to the log (`/calibration`), said in a status event
(STATUSTEXT) and kept in `results` for the command that asked.
"""

from __future__ import annotations

import math

import numpy as np

from firmware_app.events import Severity

_ACC_BITS, _GYR_BITS = 0x0C, 0x30  # CALIB_STAT: the accelerometer's and the gyro's


class Procedures:
    def __init__(self, app) -> None:
        self.app = app
        self.results: list[dict] = []
        self.stop_after = False  # the run ends when the procedure in progress does
        self._boot_hold_over = False
        self._imu: dict | None = None  # the imu procedure's state while it runs
        self._chip_stat: int | None = None  # the BNO055's CALIB_STAT last seen
        self._restored = False  # the saved profile handed to the driver (first poll)
        self._restore_writes: int | None = None  # the driver's count before it, until done

    def _chip(self):
        """The IMU driver when it has the BNO055's calibration registers, else None."""
        imu = self.app.board.imu
        return imu if imu is not None and hasattr(imu, "request_profile") else None

    def _restore_profile(self) -> None:
        """At boot: the saved BNO055 profile (BNO_CAL_SET) back into the chip."""
        self._restored = True
        p = self.app.params
        if not p.get("BNO_CAL_SET"):
            return
        chip = self._chip()
        if chip is None:
            return  # a replay: the log's samples already carry it
        from firmware_app.drivers.bno055 import PROFILE_FIELDS, Bno055Profile

        prof = Bno055Profile(tuple(int(p.get("BNO_" + f)) for f in PROFILE_FIELDS))
        self._restore_writes = chip.profile_writes
        chip.set_profile(prof.to_bytes())
        self.app.emit(
            "calibration",
            Severity.INFO,
            f"BNO055 calibration profile restored (saved with CALIB_STAT "
            f"0x{int(p.get('BNO_CAL_STAT')):02X})",
        )

    def holding(self, t_ns: int, start_ns: int | None) -> bool:
        """Servos held at neutral: for a level calibration, or for the boot gyro
        calibration (gyro_cal.py) until it ends, GCAL_HOLD_S passes or the base is seen to
        move (then the start was not still: AppStatus.moving_start)."""
        app = self.app
        if app.imu.level is not None or self._imu is not None:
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

    def start_imu(self, source: str) -> bool:
        """Start the six-position IMU calibration; False while one runs or when the board's
        IMU has no calibration registers."""
        chip = self._chip()
        if chip is None or self._imu is not None or not self.app.imu.start_accel_cal():
            return False
        # the chip's offsets are read once the IMU gives samples (a read at boot would
        # hold the first sample back past SYS_IMU_TIMEOUT)
        self._imu = {"seq": chip.profile_seq, "final": False, "res": None, "asked": False}
        self.app.emit(
            "calibration",
            Severity.INFO,
            f"IMU calibration started ({source}): hold the gimbal still in each of six "
            "positions for 3 s: " + ", ".join(self.app.imu.accel_cal.missing()),
        )
        return True

    def poll(self) -> None:
        """After the IMU task: follow the chip's calibration status, feed the procedure in
        progress the chip's offsets, finish a procedure that has its result."""
        if not self._restored:
            self._restore_profile()
        elif self._restore_writes is not None:
            chip = self._chip()
            if chip.profile_writes > self._restore_writes:
                # the samples before it were uncompensated (up to ±80 mg): level again
                self._restore_writes = None
                self.app.imu.restart()
        self._watch_chip()
        res = self.app.imu.take_level_result()
        if res is not None:
            self._finish_level(res)
        if self._imu is not None:
            self._poll_imu()

    def _watch_chip(self) -> None:
        chip = self._chip()
        if chip is None or not getattr(chip, "status_reads", 0):
            return  # CALIB_STAT not read yet
        stat = chip.calib_status
        if stat == self._chip_stat:
            return
        old, self._chip_stat = self._chip_stat, stat
        cal = self.app.imu.gyro_cal
        if old is not None and (old ^ stat) & _GYR_BITS and not (cal.done or cal.failed):
            cal.restart()  # the chip moved its gyro offset in the middle of the window
        if self._imu is not None and (old is None or (old ^ stat) & _ACC_BITS):
            if self.app.imu.accel_cal is not None:
                self.app.imu.accel_cal.chip_offset = None  # unknown until read again
            self._imu["seq"] = chip.profile_seq
            chip.request_profile()

    def _poll_imu(self) -> None:
        st, chip, cal = self._imu, self._chip(), self.app.imu.accel_cal
        if not st["asked"] and self.app.status.last_imu_ns is not None:
            st["asked"] = True
            chip.request_profile()
        fresh = chip.profile_seq != st["seq"]
        if st["final"]:
            if fresh:
                self._finish_imu(st["res"], chip.profile, chip.calib_status)
            return
        if fresh and cal is not None:
            st["seq"] = chip.profile_seq
            off = np.array(chip.profile.acc_offset_m_s2)
            if st.get("confirming"):
                st["confirming"] = False
                cal.confirm(off)
            cal.chip_offset = off
        if cal is not None and cal.pending is not None and not st.get("confirming"):
            st["confirming"] = True  # the chip's offset again, after the window
            chip.request_profile()
        if cal is not None and len(cal.faces) != st.get("n", 0):
            st["n"] = len(cal.faces)
            if cal.result is None:
                self.app.emit(
                    "calibration",
                    Severity.INFO,
                    f"IMU calibration: {st['n']}/6 positions; still to do: "
                    + ", ".join(cal.missing()),
                )
        res = self.app.imu.take_accel_result()
        if res is None:
            return
        if not res.ok:
            self._finish_imu(res, None, None)
            return
        st.update(final=True, res=res, seq=chip.profile_seq)  # the chip's profile, last
        chip.request_profile()

    def _finish_imu(self, res, profile, chip_stat) -> None:
        from firmware_app.drivers.bno055 import PROFILE_FIELDS

        app = self.app
        self._imu = None
        rec = {
            "procedure": "imu",
            "ok": res.ok,
            "accel_offset_raw_m_s2": list(res.offset),
            "accel_scale": list(res.scale),
            "fit_residual_m_s2": res.residual,
            "reason": res.reason,
            "saved_to": None,
        }
        if res.ok:
            # The host's correction applies to the outputs the saved profile compensates.
            chip_ofs = np.array(profile.acc_offset_m_s2)
            ofs = np.array(res.offset) - chip_ofs
            rec.update(
                chip_calib_stat=int(chip_stat),
                chip_profile=list(profile.values),
                accel_offset_m_s2=[float(v) for v in ofs],
            )
            sets = [("BNO_CAL_SET", 1), ("BNO_CAL_STAT", int(chip_stat))]
            sets += [("BNO_" + f, int(v)) for f, v in zip(PROFILE_FIELDS, profile.values)]
            sets += [(f"INS_ACCOFFS_{a}", float(v)) for a, v in zip("XYZ", ofs)]
            sets += [(f"INS_ACCSCAL_{a}", float(v)) for a, v in zip("XYZ", res.scale)]
            mg = ofs / 9.80665 * 1e3
            text = (
                f"IMU calibration: BNO055 profile saved (CALIB_STAT 0x{int(chip_stat):02X}); "
                f"accelerometer offset {mg[0]:+.1f} {mg[1]:+.1f} {mg[2]:+.1f} mg beyond the "
                "chip's, scale " + " ".join(f"{v:.4f}" for v in res.scale)
            )
            if (int(chip_stat) & _ACC_BITS) != _ACC_BITS:
                text += " (the chip's own accelerometer calibration is not complete)"
            self._apply_and_save(sets, text, rec)
        else:
            app.emit("calibration", Severity.WARNING, f"IMU calibration failed: {res.reason}")
        self._record(rec)

    def _apply_and_save(self, sets, text: str, rec: dict) -> None:
        """Set the procedure's parameters, save them, say so."""
        app = self.app
        t = app._tick_t_ns
        for name, v in sets:
            ev = app.params.set_now(name, v, "calibration", t)
            if app.log is not None:
                app.log.write_param_event(ev)
        app._refresh_params()
        try:
            rec["saved_to"] = app.save_params()
        except Exception as e:  # a read-only or full disk: the result holds until reboot
            app.emit("calibration", Severity.ERROR, f"{text}; NOT saved: {e}")
        else:
            where = rec["saved_to"]
            text += f", saved to {where}" if where else ", not saved (no parameter file)"
            app.emit("calibration", Severity.INFO, text)

    def _record(self, rec: dict) -> None:
        app = self.app
        if app.log is not None:
            app.log.write_json("/calibration", "CalibrationResult", rec, app._tick_t_ns)
        self.results.append(rec)
        if self.stop_after:
            app.stop_requested = True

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
            # The IMU's level is now the camera's: the skyline's first reference takes
            # it (CAM_REF_IMU) instead of assuming the camera level at that moment.
            sets = (("AHRS_TRIM_X", float(res.trim_x)), ("AHRS_TRIM_Y", float(res.trim_y)),
                    ("CAM_REF_IMU", 1))  # fmt: skip
            text = (
                f"level calibration: trim roll {math.degrees(res.trim_x):+.3f} deg, "
                f"pitch {math.degrees(res.trim_y):+.3f} deg (AHRS_TRIM_X/Y)"
            )
            self._apply_and_save(sets, text, rec)
        else:
            app.emit("calibration", Severity.WARNING, f"level calibration failed: {res.reason}")
        self._record(rec)


PROCEDURES = ("level", "imu")


def start_procedure(app, name: str) -> None:
    """A `calibrate` command's procedure, from the first tick; the run ends with it."""
    if name not in PROCEDURES:
        raise ValueError(f"no calibration procedure {name!r} (known: {', '.join(PROCEDURES)})")
    app.procedures.stop_after = True
    started = getattr(app.procedures, f"start_{name}")("command line")
    if not started:
        raise ValueError(f"the {name} calibration cannot run on this board")
