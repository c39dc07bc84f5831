"""MAVLink under load: what the telemetry task costs, and whether a flood of traffic can
overrun the 200 Hz tick.

Three runs of the hover scenario (no camera, lockstep, wall-clock task timing):
  baseline   no MAVLink link at all;
  idle       the endpoint on a memory link, nobody talking (it still sends 20 Hz status);
  flood      skyline_tools/mavfuzz frames (valid, mutated, garbage) fed faster than the default
             per-tick budget (MAV_RX_MAX 16 messages, MAV_RX_BYTES 4 KiB) can take them.
For each: control-task overruns, tick overruns (sum of tasks > 5 ms), and the telemetry
task's median and max run time. The peer is pymavlink's own parser: our per-message cost
(parse + dispatch + handlers) against `MAVLink.parse_buffer` alone on the same frames.
"""

from __future__ import annotations

import os
import statistics
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from firmware_app.app import build_param_table  # noqa: E402
from firmware_app.telemetry.links import MemoryTransport  # noqa: E402
from skyline_sim.hil import run_scenario  # noqa: E402
from skyline_sim.scenario import load_scenario  # noqa: E402
from skyline_tools.mavfuzz import frames  # noqa: E402

DURATION_S = 20.0
FLOOD_PER_TICK = 20  # frames per 5 ms tick = 4000 frames/s, 5x the default budget


def run(kind: str) -> dict:
    table = build_param_table()
    link = None
    on_tick = None
    stats = {"fed": 0}
    if kind != "baseline":
        link, _peer = MemoryTransport.pair()
        link.capacity = 1 << 22
    if kind == "flood":
        gen = frames(10**7, np.random.default_rng(1))

        def on_tick(tick, app, world):
            link.feed(b"".join(next(gen) for _ in range(FLOOD_PER_TICK)))
            stats["fed"] += FLOOD_PER_TICK

    app_ref = {}

    def keep(tick, app, world):
        app_ref["app"] = app
        if on_tick is not None:
            on_tick(tick, app, world)

    summ = run_scenario(
        load_scenario("hover"),
        table,
        None,
        duration_s=DURATION_S,
        camera=False,
        mavlink=link,
        on_tick=keep,
    )
    app = app_ref["app"]
    st = app.scheduler.stats()
    by = {t.name: t for t in st.tasks}
    out = {
        "kind": kind,
        "ticks": st.ticks,
        "tick_overruns": st.overruns,
        "control_overruns": by["control"].overruns,
        "control_calls": by["control"].calls,
        "telemetry_us_median": by["telemetry"].run_us_median,
        "telemetry_us_max": by["telemetry"].run_us_max,
        "telemetry_overruns": by["telemetry"].overruns,
        "rtf": summ.realtime_factor,
    }
    if app.mavlink is not None:
        c = app.mavlink.counters
        out["handled"] = (
            c.rx_msgs + c.rx_bad_crc + c.rx_bad_frame + c.rx_unknown_id + c.rx_rejected_signature
        )
        out["fed"] = stats["fed"]
        out["waiting_bytes"] = link.inbox_bytes
        out["link_dropped_bytes"] = link.stats.rx_dropped_bytes
    return out


def per_message_cost(n: int = 20000) -> tuple[float, float]:
    """µs per frame: pymavlink parse only, against our endpoint (parse + handle)."""
    from firmware_app.telemetry.mavlink_gimbal import MavlinkGimbal

    data = b"".join(frames(n, np.random.default_rng(2)))
    peer = mavlink.MAVLink(None)
    peer.robust_parsing = True
    t = time.perf_counter()
    got = 0
    m = peer.parse_char(data)
    while m is not None:
        got += 1
        m = peer.parse_char(b"")
    t_pym = (time.perf_counter() - t) / got * 1e6

    class App:  # the endpoint's view of the app, without a simulator
        def __init__(self):
            from firmware_app.app import AppStatus

            self.params = build_param_table()
            self.params.set_now("MAV_RX_MAX", 200, "bench")
            self.params.set_now("MAV_RX_BYTES", 65536, "bench")
            self.status = AppStatus()
            self.setpoint = (0.0, 0.0)
            self.last_gyro = (0.0, 0.0, 0.0)

        def command(self, mode, r, p, src):
            self.setpoint = (r, p)
            self.status.mode = mode

        def emit(self, kind, severity, text, origin="app"):
            from firmware_app.events import StatusEvent

            self.status.events.append(StatusEvent(0, kind, severity, text, origin))

        def save_params(self):
            return None

    link, _peer = MemoryTransport.pair()
    link.capacity = 1 << 30
    gim = MavlinkGimbal(link, App())
    chunk = 65536
    t = time.perf_counter()
    for i in range(0, len(data), chunk):
        link.feed(data[i : i + chunk])
        while link.inbox_bytes or gim.mav.buf_len():
            before = gim.mav.buf_len() + link.inbox_bytes
            gim.endpoint.receive()
            if gim.mav.buf_len() + link.inbox_bytes == before:
                break
    c = gim.counters
    handled = c.rx_msgs + c.rx_bad_crc + c.rx_bad_frame + c.rx_unknown_id + c.rx_rejected_signature
    t_ours = (time.perf_counter() - t) / max(handled, 1) * 1e6
    return t_pym, t_ours


def main() -> None:
    rows = [run(k) for k in ("baseline", "idle", "flood")]
    print(f"hover {DURATION_S:.0f} s, lockstep, no camera; flood {FLOOD_PER_TICK * 200} frames/s")
    print(
        f"{'run':<9} {'ticks':>6} {'tick ovr':>8} {'ctl ovr':>7} {'tel med us':>10} "
        f"{'tel max us':>10} {'handled':>8} {'fed':>7}"
    )
    for r in rows:
        print(
            f"{r['kind']:<9} {r['ticks']:>6} {r['tick_overruns']:>8} {r['control_overruns']:>7} "
            f"{r['telemetry_us_median']:>10.0f} {r['telemetry_us_max']:>10.0f} "
            f"{r.get('handled', 0):>8} {r.get('fed', 0):>7}"
        )
    base, flood = rows[0], rows[2]
    print(
        f"flood vs baseline: control calls {flood['control_calls']}/{base['control_calls']}, "
        f"tick overruns {flood['tick_overruns']} vs {base['tick_overruns']}, "
        f"telemetry median {flood['telemetry_us_median']:.0f} us "
        f"(budget {2500} us)"
    )
    runs = [per_message_cost() for _ in range(3)]
    t_pym = statistics.median(r[0] for r in runs)
    t_ours = statistics.median(r[1] for r in runs)
    print(
        f"per frame: pymavlink parse {t_pym:.1f} us, ours parse+handle {t_ours:.1f} us, "
        f"ratio {t_ours / t_pym:.2f}x"
    )


if __name__ == "__main__":
    main()
