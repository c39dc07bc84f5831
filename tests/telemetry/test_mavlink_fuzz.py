"""10^5 random and mutated MAVLink frames into the running gimbal (HIL sim, lockstep):
nothing crashes, every drop is counted, the control task runs on every tick and the
commands stay inside the mechanical limits. (Wall-clock overruns under a flood are
measured by bench/mavlink_flood.py, not here: no timing in unit tests.)"""

from __future__ import annotations

import math

import numpy as np

from firmware_app.app import build_param_table
from firmware_app.flightlog import iter_records, read_log
from firmware_app.telemetry.links import MemoryTransport
from skyline_sim.hil import run_scenario
from skyline_sim.scenario import load_scenario
from skyline_tools.mavfuzz import frames

N_FRAMES = 100_000
DURATION_S = 14.0


def _run(tmp_path, n_frames, duration_s, signing_key=None, seed=20261214):
    rng = np.random.default_rng(seed)
    gen = frames(n_frames, rng)
    gimbal_end, _peer = MemoryTransport.pair()
    gimbal_end.capacity = 1 << 24
    table = build_param_table()
    table.set_now("MAV_RX_MAX", 200, "test")
    table.set_now("MAV_RX_BYTES", 65536, "test")
    ticks_left = int(duration_s * 200) - 400
    state = {"sent": 0, "max_handled": 0, "last_rx": 0, "setpoints": set()}
    per_tick = math.ceil(n_frames / ticks_left)

    def on_tick(tick, app, world):
        c = app.mavlink.counters
        handled = (
            c.rx_msgs + c.rx_bad_crc + c.rx_bad_frame + c.rx_unknown_id + c.rx_rejected_signature
        )
        state["max_handled"] = max(state["max_handled"], handled - state["last_rx"])
        state["last_rx"] = handled
        state["setpoints"].add((app.status.mode, app.setpoint))
        if tick < 200 or state["sent"] >= n_frames:
            return
        k = min(per_tick, n_frames - state["sent"])
        gimbal_end.feed(b"".join(next(gen) for _ in range(k)))
        state["sent"] += k

    log = tmp_path / "fuzz.mcap"
    summ = run_scenario(
        load_scenario("hover"),
        table,
        log,
        duration_s=duration_s,
        camera=False,
        mavlink=gimbal_end,
        on_tick=on_tick,
        signing_key=signing_key,
    )
    assert state["sent"] == n_frames
    return summ, read_log(log), state, gimbal_end


def test_fuzz_with_signing_on_changes_nothing(tmp_path):
    from firmware_app.telemetry.mavlink_gimbal import signing_key_from_config

    summ, res, state, _ = _run(tmp_path, 5000, 4.0, signing_key_from_config("k"), seed=5)
    counters = [c for c in iter_records(res, "/telemetry/mavlink")][-1]
    assert counters["rx_rejected_signature"] > 1000
    assert counters["commands"] == 0 and counters["param_sets"] == 0
    assert state["setpoints"] == {("stabilize", (0.0, 0.0))}


def test_fuzz_1e5_frames(tmp_path):
    summ, res, state, gimbal_end = _run(tmp_path, N_FRAMES, DURATION_S)
    assert res.complete, res.problem
    stats = [s for s in iter_records(res, "/loop/stats")][-1]
    control = next(t for t in stats["tasks"] if t["name"] == "control")
    telemetry = next(t for t in stats["tasks"] if t["name"] == "telemetry")
    assert control["calls"] == stats["ticks"] == summ.ticks  # never skipped
    assert telemetry["calls"] == summ.ticks // 4 or abs(telemetry["calls"] - summ.ticks / 4) <= 1
    counters = [c for c in iter_records(res, "/telemetry/mavlink")][-1]
    accounted = sum(
        counters[k]
        for k in ("rx_msgs", "rx_bad_crc", "rx_bad_frame", "rx_unknown_id", "rx_rejected_signature")
    )
    # A truncated frame swallows the start of the next, so parsed units < frames sent.
    assert 0.8 * N_FRAMES <= accounted <= 1.3 * N_FRAMES, counters
    assert counters["rx_bad_crc"] > 5000 and counters["rx_unknown_id"] > 3000
    assert counters["rx_bad_frame"] > 1000 and counters["rx_invalid_fields"] > 100
    assert counters["rx_dropped_bytes"] == 0 and gimbal_end.stats.rx_dropped_bytes == 0
    assert state["max_handled"] <= 200  # the per-tick budget held
    # Whatever the fuzzer asked, the servo commands stayed finite and within the limits.
    lim = math.radians(45) + 1e-9
    cmds = [r["command"] for r in iter_records(res, "/loop") if r.get("command")]
    assert cmds
    for c in cmds:
        assert math.isfinite(c["roll_rad"]) and abs(c["roll_rad"]) <= lim
        assert math.isfinite(c["pitch_rad"]) and abs(c["pitch_rad"]) <= lim
    print(
        f"fuzz: {N_FRAMES} frames, {accounted} parsed units, counters "
        + ", ".join(f"{k}={v}" for k, v in counters.items() if k != "t_ns")
    )
