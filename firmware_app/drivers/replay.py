"""Replay drivers: feed logged sensor records back, in capture-time order, on a SimClock.

Used by `python -m firmware_app replay`: the estimators and the controller run again over
what the sensors said, so a parameter change can be judged on a real or simulated flight.
Servo writes are recorded, not acted on; servo state comes from the log.
"""

from __future__ import annotations

from pathlib import Path

from firmware_app.clock import SimClock
from firmware_app.flightlog import FlightLogError, read_log
from firmware_app.records import BaroSample, ImuSample, ServoCommand, ServoState, from_dict


class _Stream:
    def __init__(self, records: list, clock: SimClock) -> None:
        self.records, self.clock, self.i = records, clock, 0

    def next_due(self):
        """The newest record whose capture time has passed, or None."""
        now = self.clock.now_ns()
        out = None
        while self.i < len(self.records) and self.records[self.i].t_ns <= now:
            out = self.records[self.i]
            self.i += 1
        return out


class ReplayImu(_Stream):
    def read(self) -> ImuSample | None:
        return self.next_due()


class ReplayBaro(_Stream):
    def read(self) -> BaroSample | None:
        return self.next_due()


class ReplayServos:
    def __init__(self, states: list[ServoState], clock: SimClock) -> None:
        self._s = _Stream(states, clock)
        self.last: ServoState | None = None
        self.commands: list[ServoCommand] = []
        self.healthy = True
        self.fault_message = None

    def read_state(self) -> ServoState | None:
        s = self._s.next_due()
        if s is not None:
            self.last = s
        return self.last

    def write(self, cmd: ServoCommand) -> None:
        self.commands.append(cmd)


class ReplaySource:
    def __init__(self, path: str | Path, clock: SimClock) -> None:
        res = read_log(path)
        self.log = res
        self.problem = None if res.complete else res.summary()
        imu = [from_dict("ImuSample", m.data) for m in res.messages if m.topic == "/imu"]
        baro = [from_dict("BaroSample", m.data) for m in res.messages if m.topic == "/baro"]
        loops = [from_dict("LoopRecord", m.data) for m in res.messages if m.topic == "/loop"]
        if not loops:
            # nothing to re-run: say so rather than write an empty replay and exit 0
            why = f" ({self.problem})" if self.problem else ""
            raise FlightLogError(f"{path}: no loop records to replay{why}")
        states = [lr.servo for lr in loops if lr.servo is not None]
        self.ticks = [lr.tick for lr in loops]
        self.start_ns = loops[0].t_ns
        self.imu = ReplayImu(imu, clock)
        self.baro = ReplayBaro(baro, clock)
        self.servos = ReplayServos(states, clock)
        self.truth = [m for m in res.messages if m.topic == "/sim/truth"]
        self.metadata = res.metadata
