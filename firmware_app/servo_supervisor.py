"""Servo supervision: hardware errors, reboots, and the torque-off at shutdown.

A Dynamixel that reports a hardware error has turned its own torque off (its Shutdown
register): the supervisor says so, reboots it after SRV_REBOOT_S, at most SRV_REBOOT_N
times a run, and the other axis goes on stabilising (docs/faults.md).
"""

from __future__ import annotations

from firmware_app.events import Emit, Severity

_HW_ERRORS = (
    (0x01, "input voltage"),
    (0x04, "overheating"),
    (0x08, "encoder"),
    (0x10, "electrical shock"),
    (0x20, "overload"),
)
REBOOT_NS = 200_000_000  # boot time of an XM430 after a reboot instruction


def hw_error_text(bits: int) -> str:
    return ", ".join(n for b, n in _HW_ERRORS if bits & b) or "unknown"


class ServoSupervisor:
    def __init__(self, emit: Emit) -> None:
        self._emit = emit
        self._fault: list[tuple[int, int] | None] = [None, None]  # per axis: (first seen, bits)
        self._restore_at: list[int | None] = [None, None]
        self.reboots = 0

    def _say(self, severity: Severity, text: str) -> None:
        self._emit("servo", severity, text)

    def check(self, t: int, bus, srv) -> None:
        """Called every 20 control ticks with the servo bus and the SRV_ snapshot."""
        axes = getattr(bus, "hw_error_axes", None)
        if axes is None:
            return
        for axis, err in enumerate(axes):
            name = ("roll", "pitch")[axis]
            seen = self._fault[axis]
            due = self._restore_at[axis]
            if due is not None and t >= due:
                self._restore_at[axis] = None
                ok = bus.restore(axis)
                self._say(
                    Severity.INFO if ok else Severity.ERROR,
                    f"servo {name}: "
                    + ("back after reboot" if ok else "still in error after reboot"),
                )
                if ok:
                    self._fault[axis] = None
                    continue
                seen = self._fault[axis] = (t, bus.hw_error_axes[axis])
            if err and seen is None:
                self._fault[axis] = (t, err)
                self._say(
                    Severity.ERROR,
                    f"servo {name}: hardware error 0x{err:02X} ({hw_error_text(err)}): "
                    "torque off on that axis",
                )
            elif seen is not None and due is None and t - seen[0] >= srv.reboot_s * 1e9:
                if self.reboots >= srv.reboot_n:
                    if self.reboots == srv.reboot_n:
                        self._say(
                            Severity.CRITICAL,
                            f"servo {name}: no reboots left (SRV_REBOOT_N); axis off",
                        )
                        self.reboots += 1
                    continue
                self.reboots += 1
                if bus.reboot(axis):
                    self._restore_at[axis] = t + REBOOT_NS
                    self._say(Severity.WARNING, f"servo {name}: rebooting (#{self.reboots})")
                else:
                    self._fault[axis] = (t, seen[1])

    def shutdown(self, servos) -> None:
        """End of run (SIGTERM, Ctrl-C, duration): torque off, said in the log."""
        if servos is None:
            return
        try:
            ok = servos.set_torque(False)
        except Exception as e:  # the log must still be finalised
            ok = False
            self._say(Severity.ERROR, f"servos: torque-off failed: {e}")
        if ok is not False:
            self._say(Severity.INFO, "servos: torque off (shutdown)")
        else:
            self._say(
                Severity.ERROR, "servos: torque-off write failed; servos may still hold torque"
            )
