"""`skyline-gimbal`: every command (run on any board, replay, params, evaluate, protocol,
faults). On a gimbal without the simulator installed it still runs the firmware's."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    try:
        from skyline_sim.cli import main as full
    except ImportError as e:  # the [sim] extra (mujoco) is not installed
        from firmware_app.cli import main as firmware_only

        if "--debug" in (argv or sys.argv[1:]):
            print(f"note: simulator commands unavailable ({e})", file=sys.stderr)
        return firmware_only(argv)
    return full(argv)
