"""MAVLink 2 fuzz frames, seeded: for the telemetry fuzz test and the flood benchmark.

`frames(n, rng)` yields n byte strings, a mix of:
- well-formed messages of every type the gimbal handles, with random field values (NaN,
  inf, huge, negative, random names and flags) and right CRCs;
- well-formed frames with random payload bytes for random known ids;
- unknown message ids (framed and CRC'd as if they were real);
- bad CRC (one byte flipped), truncated frames, frames with a bogus signature block,
  wrong incompat flags, and plain garbage.
"""

from __future__ import annotations

import math
import struct

import numpy as np
from pymavlink.dialects.v20 import common as mavlink
from pymavlink.generator.mavcrc import x25crc

GIMBAL = (1, 154)
_HANDLED = [
    mavlink.MAVLINK_MSG_ID_HEARTBEAT,
    mavlink.MAVLINK_MSG_ID_GIMBAL_DEVICE_SET_ATTITUDE,
    mavlink.MAVLINK_MSG_ID_GIMBAL_MANAGER_SET_ATTITUDE,
    mavlink.MAVLINK_MSG_ID_AUTOPILOT_STATE_FOR_GIMBAL_DEVICE,
    mavlink.MAVLINK_MSG_ID_ATTITUDE,
    mavlink.MAVLINK_MSG_ID_COMMAND_LONG,
    mavlink.MAVLINK_MSG_ID_COMMAND_INT,
    mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST,
    mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ,
    mavlink.MAVLINK_MSG_ID_PARAM_SET,
]
_KNOWN = sorted(mavlink.mavlink_map)
_COMMANDS = [205, 245, 511, 512, 1000, 1001, 400, 0, 65535]
_NAMES = [b"CTL_RLL_P", b"MNT_PIT_MAX", b"PF_N", b"MAV_ATT_RATE", b"SYS_SYSID", b"NOPE", b""]


def _float(rng: np.random.Generator) -> float:
    r = rng.random()
    if r < 0.1:
        return math.nan
    if r < 0.15:
        return math.inf if rng.random() < 0.5 else -math.inf
    if r < 0.2:
        return float(rng.choice([0.0, -0.0, 1e38, -1e38, 1e-45]))
    return float(rng.normal(0.0, 100.0) if rng.random() < 0.5 else rng.uniform(-2, 2))


def frame(msg_id: int, payload: bytes, seq: int = 0, src=(7, 1), crc_extra=None) -> bytes:
    hdr = struct.pack(
        "<BBBBBBBHB",
        0xFD,
        len(payload),
        0,
        0,
        seq & 0xFF,
        src[0],
        src[1],
        msg_id & 0xFFFF,
        msg_id >> 16,
    )
    if crc_extra is None:
        cls = mavlink.mavlink_map.get(msg_id)
        crc_extra = cls.crc_extra if cls is not None else 0
    crc = x25crc(hdr[1:] + payload)
    crc.accumulate([crc_extra])
    return hdr + payload + struct.pack("<H", crc.crc)


def _structured(rng: np.random.Generator, mav: mavlink.MAVLink) -> bytes:
    f = lambda: _float(rng)  # noqa: E731
    r = rng.random()  # mostly addressed to us, before and after a sysid adoption (7)
    t = (
        GIMBAL
        if r < 0.45
        else (7, 154)
        if r < 0.8
        else (0, 0)
        if r < 0.9
        else (int(rng.integers(0, 256)), int(rng.integers(0, 256)))
    )
    k = int(rng.integers(0, len(_HANDLED)))
    mid = _HANDLED[k]
    q = [f() for _ in range(4)] if rng.random() < 0.5 else [1.0, 0.0, 0.0, 0.0]
    if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
        m = mav.heartbeat_encode(int(rng.integers(0, 40)), int(rng.integers(0, 20)), 0, 0, 4)
    elif mid == mavlink.MAVLINK_MSG_ID_GIMBAL_DEVICE_SET_ATTITUDE:
        m = mav.gimbal_device_set_attitude_encode(
            *t, int(rng.integers(0, 1 << 16)), q, f(), f(), f()
        )
    elif mid == mavlink.MAVLINK_MSG_ID_GIMBAL_MANAGER_SET_ATTITUDE:
        m = mav.gimbal_manager_set_attitude_encode(
            *t, int(rng.integers(0, 1 << 32)), int(rng.integers(0, 256)), q, f(), f(), f()
        )
    elif mid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_STATE_FOR_GIMBAL_DEVICE:
        m = mav.autopilot_state_for_gimbal_device_encode(
            *t, 0, q, 0, f(), f(), f(), 0, f(), int(rng.integers(0, 1 << 16)), 0, f()
        )
    elif mid == mavlink.MAVLINK_MSG_ID_ATTITUDE:
        m = mav.attitude_encode(0, f(), f(), f(), f(), f(), f())
    elif mid in (mavlink.MAVLINK_MSG_ID_COMMAND_LONG, mavlink.MAVLINK_MSG_ID_COMMAND_INT):
        cmd = int(rng.choice(_COMMANDS))
        p = [f() for _ in range(7)]
        if rng.random() < 0.5:  # plausible ids for REQUEST_MESSAGE/SET_MESSAGE_INTERVAL
            p[0] = float(rng.choice([283, 280, 281, 285, 148, 0, 33]))
        if cmd == 245:
            p[0] = 0.0  # never "write": a fuzzer must not rewrite a config file
        if mid == mavlink.MAVLINK_MSG_ID_COMMAND_LONG:
            m = mav.command_long_encode(*t, cmd, 0, *p)
        else:
            xy = [int(rng.integers(-(1 << 31), 1 << 31)) for _ in range(2)]
            m = mav.command_int_encode(*t, 0, cmd, 0, 0, *p[:4], *xy, p[6])
    elif mid == mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
        m = mav.param_request_list_encode(*t)
    elif mid == mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
        m = mav.param_request_read_encode(
            *t, _NAMES[int(rng.integers(0, len(_NAMES)))], int(rng.integers(-5, 200))
        )
    else:
        m = mav.param_set_encode(
            *t, _NAMES[int(rng.integers(0, len(_NAMES)))], f(), int(rng.integers(0, 12))
        )
    buf = m.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return buf


def frames(n: int, rng: np.random.Generator):
    """n fuzz frames (bytes), reproducible from the generator."""
    mav = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    for i in range(n):
        r = rng.random()
        if r < 0.45:
            yield _structured(rng, mav)
            continue
        if r < 0.6:  # random payload for a random known id, right CRC
            mid = int(_KNOWN[int(rng.integers(0, len(_KNOWN)))])
            yield frame(mid, rng.bytes(int(rng.integers(0, 256))), i)
            continue
        if r < 0.67:  # unknown id
            yield frame(int(rng.integers(60000, 1 << 24)), rng.bytes(int(rng.integers(0, 64))), i)
            continue
        good = _structured(rng, mav)
        if r < 0.8:  # bad CRC
            b = bytearray(good)
            j = int(rng.integers(1, len(b)))
            b[j] ^= 1 + int(rng.integers(0, 255))
            yield bytes(b)
        elif r < 0.88:  # truncated
            yield good[: int(rng.integers(1, len(good)))]
        elif r < 0.92:  # "signed" with a junk signature
            b = bytearray(good)
            b[2] |= mavlink.MAVLINK_IFLAG_SIGNED
            yield bytes(b) + rng.bytes(13)
        elif r < 0.95:  # incompat flags we do not know
            b = bytearray(good)
            b[2] = 0x80
            yield bytes(b)
        else:  # garbage, sometimes with a start marker in it
            g = bytearray(rng.bytes(int(rng.integers(1, 300))))
            if rng.random() < 0.5 and g:
                g[int(rng.integers(0, len(g)))] = 0xFD
            yield bytes(g)
