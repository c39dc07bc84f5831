"""The live Foxglove view (`--foxglove`): a real WebSocket client on loopback connects to
the SDK's server, subscribes, and decodes what a simulated run sends (issue 36)."""

from __future__ import annotations

import base64
import json
import os
import threading
from pathlib import Path

import numpy as np
import pytest

if os.environ.get("CI"):
    import foxglove  # noqa: F401  (CI installs the extra: a missing SDK is a failure there)
else:
    pytest.importorskip("foxglove")
from websockets.sync.client import connect  # noqa: E402

from firmware_app.telemetry.foxglove_live import LiveView, encode  # noqa: E402
from skyline_tools.foxglove_client import SUBPROTOCOL, FoxgloveClient  # noqa: E402


def _ns(stamp: dict) -> int:
    return stamp["sec"] * 1_000_000_000 + stamp["nsec"]


def test_offer_never_blocks_and_drops_when_full():
    lv = LiveView(port=0, queue_len=4, max_hz=0)
    try:
        lv._stop.set()  # the sender is stopped: nothing drains the queue
        lv._thread.join(2)
        for i in range(10):
            lv.offer("/x", "X", {"type": "object"}, {"i": i}, i)
        assert lv.offered == 10 and lv.dropped == 6
    finally:
        lv.close()


def test_a_topic_faster_than_max_hz_is_decimated_by_log_time():
    lv = LiveView(port=0, max_hz=20)
    try:
        for i in range(200):  # 1 s at 200 Hz
            lv.offer("/loop", "X", {"type": "object"}, {"i": i}, i * 5_000_000)
        lv.offer("/other", "X", {"type": "object"}, {}, 0)
        assert lv.offered == 201 and lv.offered - lv.decimated == 21
    finally:
        lv.close()


def test_non_finite_numbers_are_sent_as_null():
    assert json.loads(encode({"a": float("nan"), "b": [1.0, float("inf")], "c": {"d": 2}})) == {
        "a": None,
        "b": [1.0, None],
        "c": {"d": 2},
    }


@pytest.mark.slow
def test_a_client_subscribes_and_decodes_attitude_frames_and_annotations(tmp_path):
    """A lockstep HIL run with --foxglove semantics (the log mirrored to a live view): the
    client sees Foxglove's schemas advertised, subscribes, and decodes the fused attitude,
    the frame transforms, a JPEG frame and its annotations."""
    import cv2

    from skyline_sim.hil import run_scenario
    from skyline_sim.scenario import parse_scenario

    sc = parse_scenario(
        {
            "scenario": {"name": "live", "duration_s": 4.0, "seed": 2},
            "motion": {"keyframes": [[0.0, 0, 0, 0], [1.5, 0, 0, 0], [4.0, 8, -3, 0]]},
            "vehicle": {"altitude_m": 400.0},
            "camera": {"enabled": True, "width": 160, "height": 120, "rate_hz": 10},
            "control": {"mode": "hold"},
            "params": {"SYS_FRAME_LOG_N": 2, "CAM_REF_AFTER_S": 0.5},
        }
    )
    lv = LiveView(port=0)
    url = f"ws://127.0.0.1:{lv.port}"
    done = threading.Event()
    result = {}

    def run():
        try:
            # paced to the wall clock, as a user watching a simulation sees it
            result["r"] = run_scenario(sc, log_path=tmp_path / "run.mcap", live=lv, realtime=True)
        finally:
            done.set()

    wanted = ("/estimate/fusion", "/tf", "/camera/image", "/camera/annotations", "/log")
    with connect(url, subprotocols=[SUBPROTOCOL], open_timeout=5) as ws:
        client = FoxgloveClient(ws)
        th = threading.Thread(target=run, daemon=True)
        th.start()
        while not done.is_set():
            client.pump(0.2)
            client.subscribe(*wanted)
        client.pump(0.5)
        th.join(5)
    lv.close()
    assert "r" in result
    schemas = {c["topic"]: c["schemaName"] for c in client.channels.values()}
    assert schemas["/tf"] == "foxglove.FrameTransforms"
    assert schemas["/camera/image"] == "foxglove.CompressedImage"
    assert schemas["/camera/annotations"] == "foxglove.ImageAnnotations"
    assert schemas["/log"] == "foxglove.Log"
    m = client.messages
    att = [p for _, p in m["/estimate/fusion"]]
    assert att and all(abs(p["roll_rad"]) < 0.5 for p in att)
    tf = m["/tf"][-1][1]["transforms"]
    assert [(x["parent_frame_id"], x["child_frame_id"]) for x in tf] == [
        ("world", "vehicle"),
        ("vehicle", "gimbal"),
        ("gimbal", "camera"),
    ]
    q = tf[0]["rotation"]
    assert abs(np.linalg.norm([q["x"], q["y"], q["z"], q["w"]]) - 1) < 1e-6
    t_img, img = m["/camera/image"][-1]
    px = cv2.imdecode(np.frombuffer(base64.b64decode(img["data"]), np.uint8), cv2.IMREAD_COLOR)
    assert px.shape == (120, 160, 3)
    # Each annotation is stamped like the logged frame it belongs to. The live view may drop
    # any message under load (its queue, the SDK's backlog: by design), so the stamps are
    # checked against the log's frames, and the overlay against the frames that came live.
    ann = {_ns(p["points"][0]["timestamp"]): p for _, p in m["/camera/annotations"] if p["points"]}
    from firmware_app.flightlog import read_log

    frames = read_log(tmp_path / "run.mcap").topic("/camera/image")
    logged = {_ns(x.data["timestamp"]) for x in frames}
    assert ann and set(ann) <= logged, (sorted(set(ann) - logged), lv.summary())
    assert set(ann) & {_ns(p["timestamp"]) for _, p in m["/camera/image"]}, lv.summary()
    kinds = [len(a["points"]) for a in ann.values()]
    assert max(kinds) >= 2  # boundary, line (and the horizon once fusion is valid)
    assert lv.sent > 0 and lv.errors == 0, lv.last_error


LAYOUT = Path(__file__).resolve().parents[2] / "docs" / "foxglove" / "skyline-gimbal.json"


def layout_topics(layout: dict) -> set[str]:
    """Every topic the shipped layout's panels read."""
    out = set()
    for cfg in layout["configById"].values():
        im = cfg.get("imageMode", {})
        out |= {im["imageTopic"]} if im.get("imageTopic") else set()
        out |= set(im.get("annotations", {}))
        out |= set(cfg.get("topics", {}))
        out |= {p["value"].split(".")[0] for p in cfg.get("paths", [])}
        out |= {cfg[k] for k in ("topicToRender", "topicPath") if k in cfg}
    return out


def test_the_shipped_layout_reads_topics_a_sim_log_has(tmp_path):
    from firmware_app.flightlog import read_log
    from skyline_sim.hil import run_scenario
    from skyline_sim.scenario import parse_scenario

    sc = parse_scenario(
        {
            "scenario": {"name": "layout", "duration_s": 3.0, "seed": 3},
            "motion": {"keyframes": [[0.0, 0, 0, 0], [3.0, 5, -2, 0]]},
            "vehicle": {"altitude_m": 400.0},
            "camera": {"enabled": True, "width": 160, "height": 120, "rate_hz": 10},
            "control": {"mode": "hold"},
            "params": {"SYS_FRAME_LOG_N": 2, "CAM_REF_AFTER_S": 0.5},
        }
    )
    run_scenario(sc, log_path=tmp_path / "l.mcap")
    res = read_log(tmp_path / "l.mcap")
    have = {m.topic for m in res.messages}
    want = layout_topics(json.loads(LAYOUT.read_text()))
    assert {"/tf", "/camera/image", "/camera/annotations", "/log"} <= want
    assert want <= have, want - have
    schemas = {m.topic: m.schema for m in res.messages}
    assert schemas["/tf"] == "foxglove.FrameTransforms"
    assert schemas["/log"] == "foxglove.Log"
    assert schemas["/camera/annotations"] == "foxglove.ImageAnnotations"
