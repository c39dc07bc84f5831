"""Servo bus transactions over a real pty: our waiting port handler against the stock
dynamixel-sdk PortHandler (its peer).

The emulated XM430 pair runs in another process behind a pty (skyline_sim/devices/dynamixel.py
PtyBridge), as in `run --board hwsim`. Each transaction is what the servo thread does per
control tick: a Sync Write of the goal positions and a Sync Read of present velocity and
position. Reported per handler: the median CPU time of the calling thread per transaction
(the GIL is held for most of it), the median wall time, and replies lost; then the CPU
ratio waiting / polling. Rounds alternate between the handlers so machine noise hits both.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import time

import dynamixel_sdk

from firmware_app.drivers.dynamixel import DynamixelBus, open_port
from firmware_app.records import ServoCommand


def _server(conn) -> None:
    from skyline_sim.devices.dynamixel import DynamixelBusEmulator, PtyBridge, Xm430

    bridge = PtyBridge(DynamixelBusEmulator([Xm430(1), Xm430(2)]))
    conn.send(bridge.slave_name)
    conn.recv()
    bridge.stop()


def _round(port, n: int) -> tuple[float, float, int]:
    drv = DynamixelBus(port, (1, 2))
    drv.open()
    cpu, wall, lost = [], [], 0
    for i in range(n):
        c0, w0 = time.thread_time_ns(), time.perf_counter_ns()
        drv.write(ServoCommand(0, 0.01 * (i % 10), 0.0))
        lost += drv.read_state() is None
        cpu.append(time.thread_time_ns() - c0)
        wall.append(time.perf_counter_ns() - w0)
        time.sleep(0.003)  # the rest of a 5 ms control period
    drv.close()
    return statistics.median(cpu) / 1e3, statistics.median(wall) / 1e3, lost


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("-n", type=int, default=400, help="transactions a round")
    a = ap.parse_args()
    ctx = mp.get_context("spawn")
    here, there = ctx.Pipe()
    proc = ctx.Process(target=_server, args=(there,), daemon=True)
    proc.start()
    name = here.recv()
    res: dict[str, list[tuple[float, float, int]]] = {"polling (sdk)": [], "waiting (ours)": []}
    for _ in range(a.rounds):
        res["polling (sdk)"].append(_round(dynamixel_sdk.PortHandler(name), a.n))
        res["waiting (ours)"].append(_round(open_port(name), a.n))
    here.send("stop")
    proc.join(timeout=2.0)
    med = {}
    for k, rows in res.items():
        cpu = statistics.median(r[0] for r in rows)
        wall = statistics.median(r[1] for r in rows)
        lost = sum(r[2] for r in rows)
        med[k] = cpu
        print(
            f"{k:15s} CPU {cpu:6.0f} us / transaction, wall {wall:6.0f} us, "
            f"lost {lost} of {a.rounds * a.n} (medians of {a.rounds} rounds)"
        )
    print(f"CPU ratio waiting / polling = {med['waiting (ours)'] / med['polling (sdk)']:.2f}")


if __name__ == "__main__":
    main()
