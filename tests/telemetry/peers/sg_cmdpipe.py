"""Test harness module for MAVProxy: feeds MAVProxy's own command processor from a file.

MAVProxy in --daemon mode has no console; the tests append commands to the file named by
SG_CMD_FILE and this module (loaded with `--cmd "module load sg_cmdpipe"`) hands each new
line to MAVProxy exactly as if it had been typed. Only the command input is ours: param
fetching, setting and `gimbal angle` are MAVProxy's own modules.
"""

import os

from MAVProxy.modules.lib import mp_module


class CmdPipe(mp_module.MPModule):
    def __init__(self, mpstate):
        super().__init__(mpstate, "sg_cmdpipe", "commands from a file (tests)")
        self.path = os.environ["SG_CMD_FILE"]
        self.offset = 0

    def idle_task(self):
        try:
            with open(self.path, encoding="utf-8") as f:
                f.seek(self.offset)
                lines = f.readlines()
                self.offset = f.tell()
        except FileNotFoundError:
            return
        for line in lines:
            line = line.strip()
            if line:
                print(f"sg_cmdpipe> {line}", flush=True)
                self.mpstate.functions.process_stdin(line)


def init(mpstate):
    return CmdPipe(mpstate)
