"""The vision pipeline of one frame: segmenter → skyline cue, ground-plane cue, and the
ground velocity from optical flow (estimation/ground_flow.py, one per keyframe interval).

How it is scheduled (in the tick, a thread, or a process) is `scheduler.py` and
`process.py`; each result keeps its frame's capture time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from firmware_app.estimation.geometry import PinholeCamera
from firmware_app.estimation.ground_flow import FlowParams, FlowResult, GroundFlow
from firmware_app.estimation.ground_plane import GroundParams, ground_observation
from firmware_app.estimation.segmenter import Segmenter
from firmware_app.estimation.skyline import LineFit, SkylineTracker
from firmware_app.params import Param, ParamGroup
from firmware_app.records import Frame, SkyObservation

CAM_PARAMS = ParamGroup(
    "CAM_",
    [
        Param(
            "FOVY",
            float,
            math.radians(48.8),
            range=(0.1, 3.0),
            units="rad",
            doc="vertical field of view (Raspberry Pi camera v2: 48.8 deg)",
            reboot=True,
        ),
        Param(
            "REF_LEVEL",
            float,
            math.radians(2.0),
            range=(0.0, 0.5),
            units="rad",
            doc="capture the skyline reference only while the IMU says |roll|,|pitch| < this",
        ),
        Param(
            "REF_AFTER_S",
            float,
            1.0,
            range=(0.0, 60.0),
            units="s",
            doc="capture the skyline reference no earlier than this after start",
        ),
        Param(
            "REF_IMU",
            int,
            0,
            range=(0, 1),
            units="",
            doc="reference attitude: 0 the start is level by procedure (thesis), 1 the IMU's",
        ),
        Param(
            "REF_STILL",
            float,
            0.04,
            range=(0.0, 1.0),
            units="rad/s",
            doc="level by procedure holds only while the camera is still at its start: a "
            "first reference taken while it turns faster than this (mean over the last "
            "0.5 s) takes the IMU's level instead (the skyline came into view mid-motion)",
        ),
    ],
)


@dataclass(frozen=True, slots=True)
class VisionResult:
    t_ns: int  # frame capture time
    skyline: SkyObservation
    fit: LineFit | None
    seg_reason: str = ""
    ground: SkyObservation | None = None
    mask: np.ndarray | None = None  # the sky probability map (kept for the overlay video)
    flow: FlowResult | None = None  # at the end of a flow keyframe interval
    camera: tuple[float, float, float, int] | None = None  # (f_y, c_x, c_y, width) in px


class VisionPipeline:
    def __init__(
        self,
        segmenter: Segmenter,
        tracker_params,
        fovy_rad: float,
        ground_params: GroundParams | None = None,
        keep_mask: bool = False,
        flow_params: FlowParams | None = None,
        calibration=None,
    ) -> None:
        """`calibration`: the lens's intrinsics and distortion (camera_calibration.py);
        without one the camera is an ideal pinhole of vertical field `fovy_rad`."""
        self.seg = segmenter
        self.calibration = calibration
        self.tracker_params = tracker_params
        self.ground_params = ground_params or GroundParams()
        self.flow_params = flow_params or FlowParams()
        self.fovy = fovy_rad
        self.keep_mask = keep_mask
        self.tracker: SkylineTracker | None = None
        self.flow: GroundFlow | None = None

    def apply_params(self, table) -> None:
        """Live tunables from a ParamTable (SKY_, SEG_, GND_), at a frame boundary."""
        self.tracker_params = table.snapshot("SKY_")
        if self.tracker is not None:
            self.tracker.params = self.tracker_params
        self.seg.params = table.snapshot("SEG_")
        self.ground_params = table.snapshot("GND_")
        self.flow_params = table.snapshot("FLOW_")
        if self.flow is not None:
            self.flow.params = self.flow_params

    def _tracker(self, frame: Frame) -> SkylineTracker:
        h, w = frame.image.shape[:2]
        if self.tracker is None or (self.tracker.cam.width, self.tracker.cam.height) != (w, h):
            cal = self.calibration
            # CalibrationError: frames of another resolution than the calibration's
            cam = PinholeCamera.from_fovy(self.fovy, w, h) if cal is None else cal.camera(w, h)
            und = cal.undistort_points if cal is not None and cal.distorted else None
            self.tracker = SkylineTracker(cam, self.tracker_params, und)
            self.flow = GroundFlow(cam, self.flow_params, und)
        return self.tracker

    def process(
        self,
        frame: Frame,
        rng: np.random.Generator,
        alt_m: float | None,
        yaw_rad: float | None = None,
        att: tuple[float, float, float] | None = None,
    ) -> VisionResult:
        """`att`: the camera's fused (roll, pitch, yaw) at the frame's capture, for the
        optical flow (no flow without it)."""
        import cv2

        trk = self._tracker(frame)
        mask = self.seg.segment(frame)
        if not mask.valid:
            obs = SkyObservation(frame.t_ns, "skyline", math.nan, math.nan, math.inf, False)
            gnd = SkyObservation(frame.t_ns, "ground", math.nan, math.nan, math.inf, False)
            flow = self.flow.interrupt(frame.t_ns, f"frame unusable ({mask.reason})")
            return VisionResult(frame.t_ns, obs, None, mask.reason, gnd, flow=flow)
        gray = cv2.cvtColor(frame.image, cv2.COLOR_RGB2GRAY)
        obs = trk.observe(frame.t_ns, mask.prob, gray, rng, alt_m, yaw_rad)
        gnd = ground_observation(
            frame.t_ns, trk.state.frame_fit, trk.cam, alt_m, self.ground_params
        )
        flow = None
        if self.flow_params.on:
            prob = mask.prob
            if prob.shape != gray.shape:
                prob = cv2.resize(prob, (gray.shape[1], gray.shape[0]))
            flow = self.flow.observe(frame.t_ns, gray, prob < 0.5, att, alt_m)
        return VisionResult(
            frame.t_ns,
            obs,
            trk.state.frame_fit,
            ground=gnd,
            mask=mask.prob if self.keep_mask else None,
            flow=flow,
            camera=(trk.cam.fy, trk.cam.cx, trk.cam.cy, trk.cam.width),
        )


def pipeline_from_table(segmenter, table, calibration=None) -> VisionPipeline:
    """A pipeline with the parameter table's SKY_, CAM_FOVY, GND_ and FLOW_ values."""
    return VisionPipeline(
        segmenter,
        table.snapshot("SKY_"),
        table.get("CAM_FOVY"),
        table.snapshot("GND_"),
        flow_params=table.snapshot("FLOW_"),
        calibration=calibration,
    )


@dataclass
class TrackerView:
    """The tracker state the reference policy reads (SkylineState's fields of that name):
    what the vision process sends back with each result, and what a backend shows
    while a new reference is on its way to the tracker."""

    ref: Any = None
    last_fit: Any = None
    frame_fit: Any = None
    ref_yaw: float | None = None
    psi: float | None = None
    psi_yaw: float | None = None

    @classmethod
    def of(cls, state) -> TrackerView:
        return cls(
            state.ref, state.last_fit, state.frame_fit, state.ref_yaw, state.psi, state.psi_yaw
        )


def pending_view(state, yaw_rad: float | None) -> TrackerView:
    """`state` with a reference set but not yet applied: the policy must not take it
    again, and the heading counts from the new reference's."""
    v = TrackerView.of(state)
    v.ref = ("pending",)
    v.ref_yaw = yaw_rad
    v.psi = 0.0 if yaw_rad is not None else None
    v.psi_yaw = yaw_rad
    return v
