"""Vision: the per-frame pipeline (segmenter → skyline and ground-plane cues), where it
runs (in the tick, a thread, or a process of its own), and the reference policy the app
sees through `front.VisionFrontEnd`."""

from firmware_app.vision.pipeline import CAM_PARAMS, TrackerView, VisionPipeline, VisionResult
from firmware_app.vision.scheduler import VisionScheduler

__all__ = ["CAM_PARAMS", "TrackerView", "VisionPipeline", "VisionResult", "VisionScheduler"]
