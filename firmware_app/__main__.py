"""`python -m firmware_app`: the firmware's own commands (run --board hw, replay, params).
The simulator's boards and lab commands are in `python -m skyline_sim` and in the `skyline-gimbal`
console script, which has both."""

import sys

from firmware_app.cli import main

if __name__ == "__main__":
    sys.exit(main())
