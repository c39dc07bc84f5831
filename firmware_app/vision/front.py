"""Vision as the app sees it: one object over the backend, the skyline reference policy and
the hand-off of each result to the fusion and the log.

Backends (`scheduler.VisionScheduler` in the tick or a thread, `process.VisionProcess` in
a process of its own) share one interface: `submit`, `released`, `reference_view`,
`set_reference`, `apply_params`, `take_notice`, `close`, and the `errors` / `last_error`
counters. The policy reads the tracker through `reference_view()`, a SkylineState or the
process's `TrackerView` of it, and changes it only through `set_reference`.

Reference policy. The first reference is taken at the fused attitude while an absolute
cue (the ground plane) holds it; without one, it is the last good fit taken while the IMU
says the camera is static and level (CAM_REF_LEVEL, no earlier than CAM_REF_AFTER_S). Once the
view has turned from it by more than SKY_MAX_YAW (as the registration measures it,
skyline.heading_since_reference), the current skyline becomes the new reference, at the
fused attitude of its frame's capture. Each hand-over adds the fused error of that
moment; the IMU's absolute level in the filter (FUS_IMU_SIGMA) keeps the chain from
drifting. Every reference is stored in the skyline panorama (estimation/panorama.py):
when the view turns back to a stored azimuth within the parallax gate, the skyline
returns to that reference (and the fusion to its offset) instead of a new hand-over. The
panorama's odometer takes the optical flow's ground velocity and the autopilot's.
"""

from __future__ import annotations

import math

import numpy as np

from firmware_app.estimation import segmenter as seg_mod
from firmware_app.estimation import skyline as sky_mod
from firmware_app.estimation.cam_imu import CameraImuEstimator
from firmware_app.estimation.geometry import rotmat_to_axis_angle
from firmware_app.estimation.panorama import SkylinePanorama
from firmware_app.events import Emit, Severity
from firmware_app.foxglove import (
    ANNOTATIONS_TOPIC,
    IMAGE_ANNOTATIONS,
    SCHEMAS,
    image_annotations,
)
from firmware_app.records import AttitudeEstimate


def providers_text(providers: list[str], missing: list[str]) -> str:
    short = [p.replace("ExecutionProvider", "") for p in missing]
    return providers[0].replace("ExecutionProvider", "") + (
        f" ({', '.join(short)} not usable here)" if short else ""
    )


def start_vision(board, params, rng, emit: Emit) -> VisionFrontEnd | None:
    """The backend this board wants, or None (vision disabled: the reason is emitted and
    the gimbal runs IMU-only)."""
    from firmware_app.vision.pipeline import pipeline_from_table
    from firmware_app.vision.scheduler import VisionScheduler

    oracle = getattr(board, "oracle_masks", None)
    calibration = getattr(board, "camera_calibration", None)
    if calibration is not None:
        emit("vision", Severity.INFO, f"camera calibration {calibration.summary()}")
    if board.realtime and params.get("SYS_VIS_PROC") and oracle is None:
        # The segmenter is loaded (model, sha256, providers) in the vision process only.
        # The loop does not wait: it runs on the IMU until the process says it is ready.
        from firmware_app.vision.process import VisionProcess

        vision_rng = rng.spawn(1)[0]
        try:
            vp = VisionProcess(
                params.values(),
                int(vision_rng.integers(2**63)),
                nice=params.get("SYS_VIS_NICE"),
                calibration=calibration,
            )
        except Exception as e:
            emit("vision", Severity.ERROR, f"vision disabled: {e}")
            return None
        emit("vision", Severity.INFO, "vision process starting (IMU-only until it is ready)")
        return VisionFrontEnd(vp, params, vision_rng, emit)
    try:
        if oracle is not None:  # sim diagnosis: ground-truth masks, no network
            seg = seg_mod.OracleSegmenter(oracle, params.snapshot("SEG_"))
            emit("vision", Severity.NOTICE, "vision on ORACLE masks (simulator ground truth)")
        else:
            seg = seg_mod.Segmenter(params=params.snapshot("SEG_"))
            emit("vision", Severity.INFO, "vision on " + providers_text(seg.providers, seg.missing))
    except Exception as e:
        emit("vision", Severity.ERROR, f"vision disabled: {e}")
        return None
    vision_rng = rng.spawn(1)[0]  # the worker never shares the loop's generator
    pipe = pipeline_from_table(seg, params, calibration)
    sched = VisionScheduler(
        pipe, threaded=board.realtime, latency_ticks=params.get("FUS_LAT_TICKS")
    )
    return VisionFrontEnd(sched, params, vision_rng, emit)


_AUTOPILOT_V_SD = 0.2  # m/s: a GNSS velocity's accuracy, as the odometer counts it


class VisionFrontEnd:
    def __init__(self, backend, params, rng, emit: Emit) -> None:
        self.backend = backend
        self.params = params
        self.rng = rng  # the vision's own generator
        self._emit = emit
        self._errors_seen = 0
        self.rerefs = 0
        self.seg_reason = ""  # the segmenter's verdict on the last frame ("" when usable)
        self.on_flow = None  # called with each valid optical-flow velocity (ImuPath.set_flow)
        self._flow_state: str | None = None  # "" while the flow velocity is valid, or why not
        self.cam_imu = CameraImuEstimator(params.snapshot("CAMIMU_")) if params.get(
            "CAMIMU_ON"
        ) else None  # fmt: skip
        self._cam_imu_logged = 0
        self.panorama = SkylinePanorama(params.snapshot("PANO_"))
        self.motion = None  # the autopilot's motion source (VehicleState.motion_at), if any
        self._pano_cur = None  # the panorama entry that is the skyline's reference now
        self._pending = None  # a reference to store once the camera's intrinsics are known
        self._depth = 0  # hand-overs between the reference now and the chain's start
        self._camera = None  # (f_y, c_x, c_y, width) of the last vision result
        self._last_frame_ns: int | None = None
        self.returns = 0  # returns to a stored reference
        self.too_old = 0  # results older than the gyro history: not fused
        self._late_since: int | None = None  # start of the current run of such results

    # ----- camera task: a new frame ---------------------------------------------------------
    def on_frame(self, f, tick: int, t_ns: int, start_ns: int | None, status, fusion, log):
        self._odometry(t_ns)
        view = self.backend.reference_view()
        if view is not None and view.ref is None:
            self._maybe_reference(view, t_ns, start_ns, status, fusion, log)
        elif view is not None and self.params.get("SKY_REREF"):
            self._maybe_rereference(view, t_ns, status, fusion, log)
        yaw = status.imu_estimate.yaw_rad if status.imu_estimate else None
        att = fusion.attitude_at(f.t_ns) if yaw is not None else None
        if att is not None:
            yaw = att[2]  # the heading at the frame's capture, as the references take it
        self.backend.submit(tick, f, self.rng, status.baro_alt_m, yaw, att)

    def _maybe_reference(self, view, t_ns, start_ns, status, fusion, log) -> None:
        est = status.imu_estimate
        fit = view.last_fit
        lim = self.params.get("CAM_REF_LEVEL")
        if est is None or fit is None or start_ns is None:
            return
        if t_ns - start_ns < self.params.get("CAM_REF_AFTER_S") * 1e9:
            return
        fused = status.fused
        recent = fusion.last_absolute_ns is not None and t_ns - fusion.last_absolute_ns < 1e9
        if recent and fused is not None and fused.valid and fit.t_ns is not None:
            # An absolute cue (the ground plane's true horizon) holds the fused estimate:
            # the reference takes it, at its frame's capture, whatever the attitude (in a
            # coordinated turn the IMU says "level" at any bank).
            att = fusion.attitude_at(fit.t_ns)
            if att is not None:
                self.backend.set_reference(fit, att[0], att[1], status.baro_alt_m, att[2])
                self._store(fit, att[0], att[1], att[2], status.baro_alt_m, 0, t_ns)
                self._new_reference("absolute", *att, t_ns, fusion, log, fit)
                self._emit("vision", Severity.INFO, "skyline reference captured (ground horizon)")
                return
        if fusion.absolute_pending():
            return  # the true horizon is about to be trusted: take the reference from it
        if abs(est.roll_rad) < lim and abs(est.pitch_rad) < lim:
            # "Level by procedure" needs the still, level start of the thesis's protocol;
            # after a start in motion the camera may be degrees off level when the IMU
            # first says it is within CAM_REF_LEVEL, so the IMU's level is taken instead
            # (and tracked: Fusion.new_reference).
            moving = bool(getattr(status, "moving_start", False))
            turning = self._turning(fusion)
            imu = bool(self.params.get("CAM_REF_IMU")) or moving or turning
            r, p, y = 0.0, 0.0, est.yaw_rad
            if imu:
                # The IMU's level at the fitted frame's capture, not now: the frame is a
                # vision latency old, and a camera still settling moves degrees in it.
                if fit.t_ns is None:
                    return
                at = fusion.attitude_at(fit.t_ns, (est.roll_rad, est.pitch_rad))
                if at is None:
                    return
                r, p, y = at
            self.backend.set_reference(fit, r, p, status.baro_alt_m, y)
            self._store(fit, r, p, y, status.baro_alt_m, 0, t_ns)
            self._new_reference("imu" if imu else "initial", r, p, y, t_ns, fusion, log, fit)
            how = (
                " at the IMU's level (the start was not still)"
                if moving
                else " at the IMU's level (the camera was turning)"
                if turning
                else ""
            )
            self._emit("vision", Severity.INFO, "skyline reference captured" + how)

    def _turning(self, fusion) -> bool:
        """The camera turned faster than CAM_REF_STILL over the last 0.5 s (the gyro's
        rotation over that window): not the still start that level by procedure means
        (a mixed sequence's skyline comes into view seconds into the motion)."""
        lim = self.params.get("CAM_REF_STILL")
        if lim <= 0:
            return False
        now = fusion.t_ns  # the last IMU sample's time (the history's newest)
        dR = fusion.hist.delta(now - 500_000_000, now)
        if dR is None:
            return False  # not 0.5 s of history yet: the boot's still start
        return rotmat_to_axis_angle(dR)[1] > lim * 0.5

    def _maybe_rereference(self, st, t_ns, status, fusion, log) -> None:
        est, fused = status.imu_estimate, status.fused
        if est is None or fused is None or not fused.valid or st.frame_fit is None:
            return
        if st.ref_yaw is None:
            return
        dyaw = sky_mod.heading_since_reference(st, est.yaw_rad)
        if dyaw is None or abs(dyaw) <= self.params.get("SKY_MAX_YAW"):
            return
        fit = st.frame_fit
        # The fit is of a frame captured a vision latency ago: the reference takes the
        # attitude and heading of that moment (the fused estimate carried back by the
        # gyro), not today's; in a turn they differ by the rates × the latency.
        att = fusion.attitude_at(fit.t_ns) if fit.t_ns is not None else None
        r, p, y = att if att is not None else (fused.roll_rad, fused.pitch_rad, est.yaw_rad)
        if self._pano_cur is not None:  # the offset of the reference the view leaves
            self._pano_cur.offset = fusion.ref.snapshot()
        back = self.panorama.find(y, t_ns, self.params.get("SKY_MAX_YAW"))
        if back is not None:
            self._return_to(back, t_ns, fusion, log)
            return
        self.backend.set_reference(fit, r, p, status.baro_alt_m, y)
        self._store(fit, r, p, y, status.baro_alt_m, self._depth + 1, t_ns)
        self._new_reference("heading", r, p, y, t_ns, fusion, log, fit)
        self.rerefs += 1
        if self.rerefs in (1, 10, 100) or self.rerefs % 1000 == 0:
            self._emit(
                "vision", Severity.INFO, f"skyline re-referenced (#{self.rerefs}) at a new heading"
            )

    # ----- the skyline panorama (estimation/panorama.py) -------------------------------------
    def _store(self, fit, roll, pitch, yaw, alt_m, depth: int, t_ns: int) -> None:
        """A new reference: the panorama keeps it (when it can place it). Before the
        first result says the camera's intrinsics it waits for them (`update`)."""
        self._depth = depth
        self._pano_cur = None
        self._pending = (fit, roll, pitch, yaw, alt_m, depth, t_ns)
        self._store_pending()

    def _store_pending(self) -> None:
        if self._pending is None or self._camera is None:
            return
        fit, roll, pitch, yaw, alt_m, depth, t_ns = self._pending
        self._pending = None
        if yaw is not None:
            self._pano_cur = self.panorama.add(
                self._camera, fit, roll, pitch, yaw, alt_m, depth, t_ns,
                self.params.get("SKY_MAX_YAW"),
            )  # fmt: skip

    def _return_to(self, e, t_ns: int, fusion, log) -> None:
        """The view is back at a stored reference: the skyline registers against it and
        the fusion resumes its offset."""
        self.backend.set_reference(e.fit, e.roll, e.pitch, e.alt_m, e.yaw)
        self._pano_cur, self._depth, self._pending = e, e.depth, None
        e.uses += 1
        self.returns += 1
        self._new_reference("panorama", e.roll, e.pitch, e.yaw, t_ns, fusion, log, e.fit, e.offset)
        if self.returns in (1, 10, 100) or self.returns % 1000 == 0:
            self._emit(
                "vision",
                Severity.INFO,
                f"skyline back at a stored reference (#{self.returns}, depth {e.depth}, "
                f"parallax bound {self.panorama.parallax(e) * 1e3:.2f} mrad)",
            )

    def _odometry(self, t_ns: int) -> None:
        """The autopilot's velocity, when fresh, moves the panorama's odometer over the
        time since the last frame (the optical flow's comes in `_flow`)."""
        last, self._last_frame_ns = self._last_frame_ns, t_ns
        mot = self.motion(t_ns, 500_000_000) if self.motion is not None else None
        if mot is not None and last is not None:
            self.panorama.velocity(last, t_ns, mot[0][:2], _AUTOPILOT_V_SD)

    def _new_reference(self, why, roll, pitch, yaw, t_ns, fusion, log, fit, resume=None) -> None:
        """The fusion restarts its offset tracking (or resumes a stored reference's), and
        the log records the hand-over (skyline_tools/fusion_replay.py replays them from
        it): when it was taken (`t_ns`), the capture time of the frame it was taken on, the
        attitude given to it, its panorama entry (None: not stored) and its skyline (the
        boundary points, px; the overlay video draws it)."""
        fusion.new_reference(why, resume)
        if log is not None:
            rec = {"t_ns": t_ns, "why": why, "roll_rad": roll, "pitch_rad": pitch}
            rec["yaw_rad"] = yaw
            rec["frame_t_ns"] = fit.t_ns
            b = fit.boundary if fit.boundary is not None else fit.points
            rec["boundary"] = np.round(np.asarray(b, float), 2).tolist()
            e = self._pano_cur
            rec["entry"] = e.key if e is not None else None
            rec["depth"] = self._depth
            log.write_json("/vision/reference", "SkylineReference", rec, t_ns)

    # ----- fusion task: results released by now into the fusion --------------------------
    def update(self, tick: int, now_ns: int, fusion, app_rng, log) -> bool:
        """The results released by now into the fusion; whether there was one."""
        vp = self.backend
        fused_any = False
        if vp.take_notice() is not None:
            self._emit(
                "vision",
                Severity.INFO,
                f"vision on {providers_text(vp.providers, vp.missing)}, own process",
            )
        if vp.errors != self._errors_seen:
            self._errors_seen = vp.errors
            if vp.errors in (1, 10, 100) or vp.errors % 1000 == 0:
                self._emit(
                    "vision", Severity.WARNING, f"vision error #{vp.errors}: {vp.last_error}"
                )
        for res in vp.released(tick):
            self.seg_reason = res.seg_reason
            self._check_age(res.t_ns, now_ns, fusion.hist.keep_ns)
            if res.camera is not None:
                self._camera = res.camera
                self._store_pending()
            if res.flow is not None:
                self._flow(res.flow, now_ns, log)
            cues = [res.skyline] + ([res.ground] if res.ground is not None else [])
            cim = self.cam_imu
            if cim is not None:
                if res.skyline.valid:
                    cim.add_frame(res.skyline.t_ns, res.skyline.roll_rad, res.skyline.pitch_rad)
                if cim.converged:  # the cues at their capture time, in the IMU's axes
                    cues = [cim.apply(ob) for ob in cues]
            fusion.on_cues(cues, app_rng)
            fused_any = True
            if log is None:
                continue
            f = res.fit
            log.write_json(
                "/vision/line",
                "VisionLine",
                {
                    "t_ns": res.t_ns,
                    "m": f.m if f is not None else None,
                    "b": f.b if f is not None else None,
                    "rms_px": f.rms_px if f is not None else None,
                    "n": f.n if f is not None else 0,
                    "skyline_valid": res.skyline.valid,
                    "ground_valid": bool(res.ground is not None and res.ground.valid),
                    "seg_reason": res.seg_reason,
                },
                now_ns,
            )
            if res.t_ns in log.frame_stamps and res.camera is not None:
                self._annotate(res, fusion, log, now_ns)
            for ob in cues:
                if ob.valid:
                    est = AttitudeEstimate(
                        ob.t_ns, ob.cue, ob.roll_rad, ob.pitch_rad, 0.0, ob.var_rad2
                    )
                    log.write(f"/estimate/{ob.cue}", est, log_time_ns=now_ns)
        if self.cam_imu is not None:
            self._update_cam_imu(fusion, now_ns, log)
        return fused_any

    def _check_age(self, frame_ns: int, now_ns: int, keep_ns: int) -> None:
        """A result whose frame is older than the gyro history cannot be carried to now:
        the fusion drops its cues (and the flow has no attitude for it). Said when such
        results start and when they stop, with their age: a camera or vision process that
        falls behind (a capture queue, a starved process) otherwise shows only as the
        control falling back to the IMU."""
        age = now_ns - frame_ns
        if age > keep_ns:
            self.too_old += 1
            if self._late_since is None:
                self._late_since = now_ns
                self._emit(
                    "vision",
                    Severity.WARNING,
                    f"vision results {age * 1e-9:.2f} s old, older than the gyro history "
                    f"(FUS_HIST_S {keep_ns * 1e-9:g} s): not fused until they catch up",
                )
        elif self._late_since is not None:
            self._emit(
                "vision",
                Severity.NOTICE,
                f"vision results fused again ({age * 1e-9:.2f} s old) after "
                f"{(now_ns - self._late_since) * 1e-9:.1f} s too late ({self.too_old} so far)",
            )
            self._late_since = None

    @staticmethod
    def _annotate(res, fusion, log, now_ns: int) -> None:
        """foxglove.ImageAnnotations for a frame that was logged (foxglove.py): its
        boundary and line, and the horizon of the fused attitude (at release: about a
        frame after the capture)."""
        fy, cx, cy, width = res.camera
        fused = fusion.estimate()
        att = (fused.roll_rad, fused.pitch_rad) if fused.valid else None
        ann = image_annotations(res.t_ns, width, res.fit, (fy, cx, cy), att)
        log.write_json(
            ANNOTATIONS_TOPIC, IMAGE_ANNOTATIONS, ann, now_ns, SCHEMAS[IMAGE_ANNOTATIONS]
        )

    def _update_cam_imu(self, fusion, now_ns: int, log) -> None:
        """The online camera-IMU estimate (cam_imu.py): said once it converges, logged on
        /vision/cam_imu every 100 pairs."""
        cim = self.cam_imu
        if cim.update(fusion.hist):
            e = cim.estimate()
            self._emit(
                "calibration",
                Severity.INFO,
                f"camera-IMU: frame stamps {e.dt_s * 1e3:+.1f} +- {e.dt_sd * 1e3:.1f} ms late, "
                f"camera yawed {math.degrees(e.yaw_rad):+.2f} +- "
                f"{math.degrees(e.yaw_sd):.2f} deg on the IMU: used by the cues from now",
            )
        if log is not None and cim.n >= self._cam_imu_logged + 100:
            self._cam_imu_logged = cim.n
            e = cim.estimate()
            rec = {"t_ns": now_ns, "dt_s": e.dt_s, "dt_sd_s": e.dt_sd, "yaw_rad": e.yaw_rad,
                   "yaw_sd_rad": e.yaw_sd, "n": e.n, "rejected": cim.rejected,
                   "residual_rad": e.residual_rad, "converged": e.converged}  # fmt: skip
            log.write_json("/vision/cam_imu", "CameraImuEstimate", rec, now_ns)

    def _flow(self, fr, now_ns: int, log) -> None:
        """An optical-flow result: to the IMU path when valid, to the log
        either way, and a status event when it starts or stops being valid (with why)."""
        if fr.valid:
            self.panorama.velocity(fr.t0_ns, fr.t1_ns, fr.v_enu[:2], fr.sd_m_s)
        if fr.valid and self.on_flow is not None:
            self.on_flow(fr, now_ns, self.params.snapshot("FLOW_"))
        state = "" if fr.valid else fr.reason
        if (state == "") != (self._flow_state == ""):
            if state == "":
                self._emit("vision", Severity.INFO, "optical-flow ground velocity valid")
            elif self._flow_state is not None:
                self._emit("vision", Severity.NOTICE, f"optical-flow velocity lost: {state}")
        self._flow_state = state
        if log is not None:
            rec = {
                "t_ns": fr.t_ns,
                "t0_ns": fr.t0_ns,
                "t1_ns": fr.t1_ns,
                "valid": fr.valid,
                "ve_m_s": fr.v_enu[0] if fr.valid else None,
                "vn_m_s": fr.v_enu[1] if fr.valid else None,
                "vu_m_s": fr.v_enu[2] if fr.valid else None,
                "heading_rad": fr.heading_rad if fr.valid else None,
                "sd_m_s": fr.sd_m_s if fr.valid else None,
                "n": fr.n,
                "rms_px": fr.rms_px if fr.valid else None,
                "yaw_rate_err": fr.yaw_rate_err if fr.valid else None,
                "yaw_rate_sd": fr.yaw_rate_sd if fr.valid else None,
                "reason": fr.reason,
            }
            log.write_json("/vision/flow", "FlowVelocity", rec, now_ns)

    def apply_params(self, table) -> None:
        self.backend.apply_params(table)
        self.panorama.params = table.snapshot("PANO_")
        if self.cam_imu is not None:  # its thresholds apply live, as the fusion's do
            self.cam_imu.params = table.snapshot("CAMIMU_")

    def close(self) -> None:
        self.backend.close()
