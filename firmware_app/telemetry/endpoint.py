"""The MAVLink transport endpoint: framing, signing, the receive budget, dispatch, sending.

One endpoint per link. It owns the parser and encoder (pymavlink's generated dialect), the
counters, the system id (adopted from the first autopilot heard, MAV_ADOPT_SYSID) and
link-loss detection. The protocol parts (device, manager, parameters, vehicle state)
register their message and command handlers here and send through `send`.

Nothing here blocks, reads a clock or raises into the loop: bad input is counted
(`MavCounters`), never thrown.
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from firmware_app.events import Severity
from firmware_app.params import Param, ParamGroup
from firmware_app.telemetry.links import Transport

try:  # the generated dialect; pymavlink is a core dependency
    from pymavlink.dialects.v20 import common as mavlink
    from pymavlink.generator.mavcrc import x25crc
except ImportError as e:  # pragma: no cover - packaging error
    raise ImportError("firmware_app.telemetry needs pymavlink >= 2.4.40") from e

COMP_ID = mavlink.MAV_COMP_ID_GIMBAL  # 154
SIGN_EPOCH_S = 1420070400  # MAVLink signing timestamps count 10 us from 2015-01-01
_MAX_PARSER_BACKLOG = 8192  # bytes held in the parser between ticks before dropping

PARAMS = ParamGroup(
    "MAV_",
    [
        Param(
            "ATT_RATE",
            int,
            20,
            range=(10, 50),
            units="Hz",
            doc="GIMBAL_DEVICE_ATTITUDE_STATUS rate (never below 10 Hz)",
        ),
        Param("MGR_RATE", int, 5, range=(1, 10), units="Hz", doc="GIMBAL_MANAGER_STATUS rate"),
        Param(
            "PARAM_N",
            int,
            5,
            range=(1, 50),
            units="",
            doc="PARAM_VALUEs streamed per telemetry tick during a list request",
        ),
        Param(
            "RX_MAX",
            int,
            16,
            range=(1, 200),
            units="",
            doc="messages handled per telemetry tick (the rest wait, then drop)",
        ),
        Param(
            "RX_BYTES",
            int,
            4096,
            range=(280, 65536),
            units="B",
            doc="bytes read from the link per telemetry tick",
        ),
        Param(
            "ADOPT_SYSID",
            bool,
            True,
            units="",
            doc="take the system id of the first autopilot heartbeat seen",
        ),
        Param(
            "CMD_TIMEOUT",
            float,
            0.25,
            range=(0.05, 5.0),
            units="s",
            doc="a rate command older than this stops the motion",
        ),
        Param(
            "LOSS_S",
            float,
            3.0,
            range=(0.5, 60.0),
            units="s",
            doc="nothing heard this long after a peer was: link lost (hold the setpoint)",
        ),
    ],
    name="MavParams",
)


def legacy_286_crc_extra() -> int:
    """CRC-extra of AUTOPILOT_STATE_FOR_GIMBAL_DEVICE before mavlink/mavlink#1399 (2020)
    added estimator_status and landed_state to its base fields. Old dialects still send
    it; computed the way mavgen does (name, then each wire-order base field's type and
    name, arrays with their length)."""
    fields = [  # wire order: sorted by type size, as mavgen lays it out
        ("uint64_t", "time_boot_us", 0),
        ("float", "q", 4),
        ("uint32_t", "q_estimated_delay_us", 0),
        ("float", "vx", 0),
        ("float", "vy", 0),
        ("float", "vz", 0),
        ("uint32_t", "v_estimated_delay_us", 0),
        ("float", "feed_forward_angular_velocity_z", 0),
        ("uint8_t", "target_system", 0),
        ("uint8_t", "target_component", 0),
    ]
    return _crc_extra("AUTOPILOT_STATE_FOR_GIMBAL_DEVICE", fields)


def _crc_extra(name: str, fields: list[tuple[str, str, int]]) -> int:
    crc = x25crc()
    crc.accumulate_str(name + " ")
    for ftype, fname, alen in fields:
        crc.accumulate_str(ftype + " ")
        crc.accumulate_str(fname + " ")
        if alen:
            crc.accumulate([alen])
    return (crc.crc & 0xFF) ^ (crc.crc >> 8)


LEGACY_286 = struct.Struct("<Q4fIfffIfBB")


@dataclass
class MavCounters:
    rx_msgs: int = 0
    rx_bad_crc: int = 0
    rx_bad_frame: int = 0  # bad prefix, length, flags or payload
    rx_unknown_id: int = 0
    rx_rejected_signature: int = 0  # unsigned or badly signed while signing is on
    rx_not_for_us: int = 0
    rx_invalid_fields: int = 0  # NaN/inf/out-of-range values in an otherwise good message
    rx_legacy_286: int = 0
    rx_deferred_ticks: int = 0  # ticks that hit MAV_RX_MAX with data still waiting
    rx_dropped_bytes: int = 0
    tx_msgs: int = 0
    param_sets: int = 0
    param_rejects: int = 0
    commands: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


def signing_key_from_config(value: str) -> bytes:
    """64 hex digits are the key itself; anything else is a passphrase, hashed with SHA-256
    (what MAVProxy's `signing setup PASSPHRASE` does)."""
    s = value.strip()
    if not s:
        raise ValueError("empty MAVLink signing key")
    if len(s) == 64:
        try:
            return bytes.fromhex(s)
        except ValueError:
            pass
    return hashlib.sha256(s.encode("utf-8")).digest()


Handler = Callable[[Any, tuple[int, int]], None]
CommandHandler = Callable[[tuple, tuple[int, int]], "int | None"]


class MavEndpoint:
    """`app` is duck-typed: `params`, `emit(kind, severity, text, origin)`."""

    def __init__(
        self,
        transport: Transport,
        app: Any,
        signing_key: bytes | None = None,
        unix_time_s: float | None = None,
    ) -> None:
        self.link = transport
        self.app = app
        self.params = app.params.snapshot("MAV_")
        self.sysid = int(app.params.get("SYS_SYSID"))
        self.mav = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=COMP_ID)
        self.mav.robust_parsing = True
        self.counters = MavCounters()
        self.handlers: dict[int, Handler] = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._on_heartbeat,
            mavlink.MAVLINK_MSG_ID_COMMAND_LONG: self._on_command_long,
            mavlink.MAVLINK_MSG_ID_COMMAND_INT: self._on_command_int,
        }
        self.commands: dict[int, CommandHandler] = {}
        self.on_legacy_286: Callable[[tuple], None] | None = None
        self.adopted = False
        self.autopilot: tuple[int, int] | None = None
        self.t_ns = 0
        self.boot_ns: int | None = None
        self._legacy_crc = legacy_286_crc_extra()
        self._param_version = app.params.version
        self._due: dict[str, int] = {}
        self._statustext_id = 0
        self._last_rx_ns: int | None = None  # last valid message from a peer
        self.link_lost_since: int | None = None
        self.signing = signing_key is not None
        if signing_key is not None:
            if len(signing_key) != 32:
                raise ValueError("MAVLink signing key must be 32 bytes")
            s = self.mav.signing
            s.secret_key = bytes(signing_key)
            s.sign_outgoing = True
            s.link_id = 0
            # RADIO_STATUS is the one message the signing spec lets through unsigned.
            s.allow_unsigned_callback = _allow_unsigned
            if unix_time_s is not None:
                s.timestamp = max(0, int((unix_time_s - SIGN_EPOCH_S) * 1e5))

    def begin_tick(self, t_ns: int, unix_time_s: float | None) -> bool:
        """The tick's time; True when the MAV_ parameters changed since the last tick."""
        self.t_ns = t_ns
        if self.boot_ns is None:
            self.boot_ns = t_ns
        changed = self.app.params.version != self._param_version
        if changed:
            self._param_version = self.app.params.version
            self.params = self.app.params.snapshot("MAV_")
        if self.signing and unix_time_s is not None:
            s = self.mav.signing
            s.timestamp = max(s.timestamp, int((unix_time_s - SIGN_EPOCH_S) * 1e5))
        return changed

    def check_link(self) -> None:
        """Link loss: the gimbal keeps stabilising on its last setpoint (rate commands stop
        after MAV_CMD_TIMEOUT anyway) and says so; when a peer is heard again, for how long
        it was gone. Both notes go to the log and, once the link is back, to the GCS."""
        last = self._last_rx_ns
        if last is None:
            return
        gap = self.t_ns - last
        if self.link_lost_since is None and gap > self.params.loss_s * 1e9:
            self.link_lost_since = last
            self.app.emit(
                "mavlink",
                Severity.WARNING,
                f"mavlink: link lost (nothing heard for {self.params.loss_s:.1f} s); "
                "holding the last setpoint",
            )
        elif self.link_lost_since is not None and gap == 0:
            lost = (self.t_ns - self.link_lost_since) * 1e-9
            self.link_lost_since = None
            self.app.emit("mavlink", Severity.NOTICE, f"mavlink: link back after {lost:.1f} s")

    def close(self) -> None:
        self.link.close()

    # ----- receive --------------------------------------------------------------------------
    def receive(self) -> None:
        p = self.params
        mav = self.mav
        # Read only what the parser can hold: the rest waits in the link (a socket's
        # kernel buffer, which drops on overflow), so a flood costs no more per tick.
        backlog = mav.buf_len()
        data = self.link.read(max(0, p.rx_bytes - backlog))
        if backlog + len(data) > max(_MAX_PARSER_BACKLOG, p.rx_bytes):
            # A flood we cannot keep up with: keep the newest bytes, count the rest.
            drop = backlog + len(data) - max(_MAX_PARSER_BACKLOG, p.rx_bytes)
            self.counters.rx_dropped_bytes += drop
            buf = bytes(mav.buf[mav.buf_index :]) + data
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = mavlink.HEADER_LEN_V1 + 2
            data = buf[drop:]
        handled = 0
        chunk = data
        while handled < p.rx_max:
            try:
                m = mav.parse_char(chunk)
            except Exception:  # robust_parsing should catch all; count, never crash
                m = None
                self.counters.rx_bad_frame += 1
                mav.buf = bytearray()
                mav.buf_index = 0
            chunk = b""
            if m is None:
                break
            handled += 1
            self._dispatch(m)
        else:
            if mav.buf_len() > 0:
                self.counters.rx_deferred_ticks += 1

    def _dispatch(self, m: Any) -> None:
        c = self.counters
        t = m.get_type()
        if t == "BAD_DATA":
            reason = str(getattr(m, "reason", ""))
            if "CRC" in reason:
                if " 286 " in reason + " " and self._try_legacy_286(bytes(m.data)):
                    return
                c.rx_bad_crc += 1
            elif "signature" in reason:
                c.rx_rejected_signature += 1
            else:
                c.rx_bad_frame += 1
            return
        if t == "UNKNOWN" or m.get_msgId() < 0:
            c.rx_unknown_id += 1
            return
        c.rx_msgs += 1
        src = (m.get_srcSystem(), m.get_srcComponent())
        if src == (self.sysid, COMP_ID):
            return  # our own echo (a broadcast link)
        self._last_rx_ns = self.t_ns
        handler = self.handlers.get(m.get_msgId())
        if handler is None:
            return
        try:
            handler(m, src)
        except (ValueError, TypeError, OverflowError, ArithmeticError):
            c.rx_invalid_fields += 1

    def for_us(self, target_system: int, target_component: int) -> bool:
        ok = target_system in (0, self.sysid) and target_component in (0, COMP_ID)
        if not ok:
            self.counters.rx_not_for_us += 1
        return ok

    def _try_legacy_286(self, frame: bytes) -> bool:
        """A 286 whose CRC fails with today's extra: check it against the pre-2020 one."""
        if len(frame) < 12 or frame[0] != mavlink.PROTOCOL_MARKER_V2:
            return False
        plen = frame[1]
        signed = frame[2] & mavlink.MAVLINK_IFLAG_SIGNED
        end = 10 + plen
        if len(frame) < end + 2 + (13 if signed else 0):
            return False
        crc = x25crc(frame[1:end])
        crc.accumulate([self._legacy_crc])
        if crc.crc != struct.unpack("<H", frame[end : end + 2])[0]:
            return False
        if self.signing:  # a legacy frame still has to pass signing
            if not signed or not self.mav.check_signature(
                bytearray(frame[: end + 2 + 13]), frame[5], frame[6]
            ):
                self.counters.rx_rejected_signature += 1
                return True
        payload = frame[10:end].ljust(LEGACY_286.size, b"\0")[: LEGACY_286.size]
        f = LEGACY_286.unpack(payload)
        self.counters.rx_legacy_286 += 1
        self.counters.rx_msgs += 1
        if not self.for_us(f[11], f[12]):
            return True
        if self.on_legacy_286 is not None:
            self.on_legacy_286(f)
        return True

    def _on_heartbeat(self, m: Any, src: tuple[int, int]) -> None:
        is_autopilot = m.autopilot != mavlink.MAV_AUTOPILOT_INVALID and m.type not in (
            mavlink.MAV_TYPE_GCS,
            mavlink.MAV_TYPE_GIMBAL,
        )
        if not is_autopilot:
            return
        self.autopilot = src
        if self.params.adopt_sysid and not self.adopted and src[0] != self.sysid:
            self.adopted = True
            old, self.sysid = self.sysid, src[0]
            self.mav.srcSystem = self.sysid
            self.status(Severity.INFO, f"sysid {old} -> {self.sysid} (autopilot)")
        self.adopted = True

    def on_command(self, command: int, p: tuple, src: tuple[int, int]) -> None:
        """COMMAND_LONG / COMMAND_INT: the registered handler's result is acked (a handler
        that acks itself, REQUEST_MESSAGE, returns None)."""
        self.counters.commands += 1
        fn = self.commands.get(command)
        if fn is None:
            self.ack(command, mavlink.MAV_RESULT_UNSUPPORTED, src)
            return
        try:
            result = fn(p, src)
        except (ValueError, TypeError, OverflowError, ArithmeticError):
            self.counters.rx_invalid_fields += 1
            result = mavlink.MAV_RESULT_DENIED
        if result is not None:
            self.ack(command, result, src)

    def _on_command_long(self, m: Any, src: tuple[int, int]) -> None:
        if not self.for_us(m.target_system, m.target_component):
            return
        p = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
        self.on_command(m.command, p, src)

    def _on_command_int(self, m: Any, src: tuple[int, int]) -> None:
        if not self.for_us(m.target_system, m.target_component):
            return
        p = (m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z)
        self.on_command(m.command, p, src)

    # ----- transmit -------------------------------------------------------------------------
    def send(self, msg: Any) -> None:
        try:
            buf = msg.pack(self.mav)
        except Exception:  # a value that cannot be packed is a bug; count it, go on
            self.counters.rx_invalid_fields += 1
            return
        self.mav.seq = (self.mav.seq + 1) % 256
        self.counters.tx_msgs += 1
        self.link.write(buf)

    def every(self, key: str, period_ns: int) -> bool:
        due = self._due.get(key)
        if due is None or self.t_ns >= due:
            nxt = (due if due is not None else self.t_ns) + period_ns
            self._due[key] = nxt if nxt > self.t_ns else self.t_ns + period_ns
            return True
        return False

    def status(self, severity: Severity, text: str) -> None:
        """A STATUSTEXT of the endpoint's own, sent now; the app logs it as an event
        marked as sent, so the event stream does not send it twice."""
        self.app.emit("mavlink", severity, text, origin="mavlink")
        self.statustext(int(severity), text)

    def statustext(self, severity: int, text: str) -> None:
        raw = text.encode("ascii", "replace")
        if len(raw) <= 50:
            self.send(self.mav.statustext_encode(severity, raw, 0, 0))
            return
        self._statustext_id = self._statustext_id % 65535 + 1
        for seq, i in enumerate(range(0, len(raw), 50)):
            self.send(
                self.mav.statustext_encode(severity, raw[i : i + 50], self._statustext_id, seq)
            )

    def ack(self, command: int, result: int, src: tuple[int, int]) -> None:
        self.send(self.mav.command_ack_encode(command, result, 0, 0, src[0], src[1]))

    def time_boot_ms(self) -> int:
        return int((self.t_ns - (self.boot_ns or 0)) // 1_000_000) & 0xFFFFFFFF


def _allow_unsigned(mav: Any, msg_id: int) -> bool:
    return msg_id == mavlink.MAVLINK_MSG_ID_RADIO_STATUS
