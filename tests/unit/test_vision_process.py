"""The vision pipeline in its own process (firmware_app/vision/process.py): frames through
shared memory, results and the tracker's state back, the app's reference applied before
the next frame, a dead child reported and vision off. Waits are bounded polls."""

from __future__ import annotations

import time

import numpy as np
import pytest

from firmware_app.app import build_param_table
from firmware_app.records import Frame
from firmware_app.vision import VisionResult
from firmware_app.vision.process import VisionProcess


def _frame(seq: int, tilt_px: float = 12.0) -> Frame:
    """Blue sky over dark green ground, the boundary a tilted line, sensor noise."""
    h, w = 240, 320
    rng = np.random.default_rng(seq)
    v = np.arange(h)[:, None]
    u = np.arange(w)[None, :]
    sky = v < 110 + tilt_px * (u - w / 2) / (w / 2)
    img = np.empty((h, w, 3), np.float64)
    img[...] = (40, 70, 35)
    img[sky] = (120, 170, 235)
    img += rng.normal(0, 4, img.shape)
    return Frame(seq * 50_000_000, np.clip(img, 0, 255).astype(np.uint8), seq)


def _result(vp: VisionProcess, timeout_s: float = 60.0) -> list:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        got = vp.released(0)
        if got or vp.errors:
            return got
        time.sleep(0.005)
    raise AssertionError("no result from the vision process")


@pytest.fixture()
def vp():
    v = VisionProcess(build_param_table().values(), seed=1, wait_s=120.0)
    yield v
    v.close()


def test_results_come_back_with_the_tracker_state_and_a_reference_reaches_the_child(vp):
    assert vp.providers == ["CPUExecutionProvider"]  # chosen in the child, said back
    vp.submit(0, _frame(1), None, 120.0, 0.0)
    vp.submit(0, _frame(2), None, 120.0, 0.0)  # one frame in flight: skipped
    assert vp.dropped == 1
    (res,) = _result(vp)
    assert isinstance(res, VisionResult) and res.t_ns == 50_000_000
    st = vp.reference_view()
    assert st.ref is None and st.last_fit is not None  # a line, no reference yet
    assert abs(st.last_fit.m) > 0.02  # the tilted boundary
    vp.set_reference(st.last_fit, 0.0, 0.0, 120.0, 0.3)
    assert vp.reference_view().ref is not None  # pending: not captured twice
    vp.submit(1, _frame(3), None, 120.0, 0.3)  # carries the reference to the child
    (res,) = _result(vp)
    st = vp.reference_view()
    assert st.ref is not None and st.ref != ("pending",) and st.ref_yaw == pytest.approx(0.3)
    assert res.skyline.valid  # relative to the reference: same boundary, level
    assert abs(res.skyline.roll_rad) < 0.01 and abs(res.skyline.pitch_rad) < 0.01


def test_parameter_changes_reach_the_child(vp):
    vp.submit(0, _frame(1), None, 120.0, 0.0)
    (res,) = _result(vp)
    assert res.seg_reason == ""
    table = build_param_table()
    table.apply_mapping({"SEG_DARK": 128.0}, "test", "test")  # mean ~105 is now "too dark"
    vp.apply_params(table)
    vp.submit(1, _frame(2), None, 120.0, 0.0)
    (res,) = _result(vp)
    assert res.seg_reason == "too dark" and not res.skyline.valid


def test_a_dead_vision_process_is_reported_and_vision_stays_off(vp):
    vp.proc.kill()
    vp.proc.join(10.0)
    vp.submit(0, _frame(1), None, 120.0, 0.0)
    assert _result(vp) == []
    assert vp.errors == 1 and "vision process" in vp.last_error and "vision off" in vp.last_error
    vp.submit(1, _frame(2), None, 120.0, 0.0)
    assert vp.dropped >= 1 and vp.released(2) == []


def test_a_child_that_cannot_start_is_a_clear_error():
    vals = build_param_table().values()
    vals["SEG_PROVIDER"] = 1  # TensorRT, which this CPU build of onnxruntime lacks
    with pytest.raises(RuntimeError, match="vision process failed.*Tensorrt"):
        VisionProcess(vals, seed=1, wait_s=120.0)


def test_without_waiting_the_start_is_reported_when_it_is_done():
    """The app's way: frames are skipped until the child is ready (IMU-only meanwhile)."""
    v = VisionProcess(build_param_table().values(), seed=1)
    try:
        assert not v.ready
        end = time.monotonic() + 120.0
        while not v.ready and not v.errors and time.monotonic() < end:
            v.submit(0, _frame(1), None, 120.0, 0.0)  # skipped while it starts
            v.released(0)
            time.sleep(0.01)
        assert v.ready and v.notice == "ready" and v.providers == ["CPUExecutionProvider"]
        assert v.dropped >= 1
    finally:
        v.close()
    vals = build_param_table().values()
    vals["SEG_PROVIDER"] = 1
    v = VisionProcess(vals, seed=1)
    try:
        end = time.monotonic() + 120.0
        while not v.errors and time.monotonic() < end:
            v.released(0)
            time.sleep(0.01)
        assert not v.ready and v.errors == 1
        assert "failed at start" in v.last_error and "Tensorrt" in v.last_error
        assert "vision off" in v.last_error
    finally:
        v.close()
