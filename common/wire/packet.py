"""Wire format of the state packet: one per control step per side.

All fields little-endian, no padding. 132 bytes, or 148 with the auth tag (version 2;
version 1 was bytes 0..79 of this table with the CRC at 80: 84 bytes, no force channel).

======  ====  =======  ==========================================================
offset  size  type     field
======  ====  =======  ==========================================================
0       4     bytes    magic ``b"BLT1"`` (0x42 0x4C 0x54 0x31)
4       1     u8       version = 2
5       1     u8       side: 1 master, 2 slave
6       2     u16      flags: bit 0 TAG (tag appended), bit 1 SAFE_STATE (sender
                       is in its safe state); other bits reserved, sent as 0,
                       ignored by receivers
8       4     u32      sequence number, +1 per packet sent, wraps 2^32 -> 0
12      4     u32      session nonce: random per sender start (restart detection);
                       0 if the sender does not use one
16      8     u64      sample index j (control step of the sample)
24      8     i64      sample time, ns, on the sender's clock
32      48    6 x f64  X = (chi_x, chi_y, chi_phi, chi_dot_x, chi_dot_y,
                       chi_dot_phi): task position (m, m, rad) then velocity
80      24    3 x f64  force: the sender's interaction force (N, N, N m): the
                       slave's F_e (sensed or estimated), the master's F_h
104     16    2 x f64  wave: the wave variable (x, y) the sender transmits (u from
                       the master, w from the slave; 0 unless architecture wave)
120     8     f64      energy_j: the sender's cumulative energy input at its port
                       (J, time-domain passivity; non-decreasing within a session)
128     4     u32      CRC-32 (zlib / IEEE 802.3, as ``zlib.crc32``) of bytes 0..127
132     16    bytes    only if flags bit 0: HMAC-SHA256(key, bytes 0..131)
                       truncated to its first 16 bytes
======  ====  =======  ==========================================================

A receiver checks, in this order, and rejects with the first failing reason:
length >= 8 (``short``), magic (``bad_magic``), version (``bad_version``: a version-1
packet is counted here and dropped),
exact length for the TAG flag (``short``/``long``), CRC (``bad_crc``), side
(``bad_side``), tag (``missing_tag`` with a key and no tag, ``unexpected_tag``
with a tag and no key, ``bad_tag``), all twelve values finite (``non_finite``).
The CRC catches every single-bit error; the HMAC guards against forgery
(the CRC alone does not). Replays are the link layer's job (``common.wire.link``).
"""
from __future__ import annotations

import enum
import hmac
import os
import struct
import zlib
from collections.abc import Mapping
from dataclasses import dataclass

from common.errors import ConfigError

MAGIC = b"BLT1"
VERSION = 2
FLAG_TAG = 0x0001
FLAG_SAFE_STATE = 0x0002
TAG_SIZE = 16  # bytes of HMAC-SHA256 kept
MIN_KEY_SIZE = 16  # bytes

_LAYOUT = struct.Struct("<4sBBHIIQq6d3d2ddI")  # everything up to and including the CRC
_BODY = struct.Struct("<4sBBHIIQq6d3d2dd")  # the bytes the CRC covers
_HEAD = struct.Struct("<4sB")  # magic and version: checked before the length
_CRC = struct.Struct("<I")
CRC_OFFSET = 128
PACKET_SIZE = _LAYOUT.size  # 132
TAGGED_PACKET_SIZE = PACKET_SIZE + TAG_SIZE  # 148
HEADER_SIZE = 8
assert PACKET_SIZE == 132 and CRC_OFFSET == PACKET_SIZE - 4
_ZERO3 = (0.0, 0.0, 0.0)
_ZERO2 = (0.0, 0.0)

# Reasons decode() raises.
DECODE_REASONS = (
    "not_bytes", "short", "long", "bad_magic", "bad_version", "bad_crc", "bad_side",
    "missing_tag", "unexpected_tag", "bad_tag", "non_finite",
)
# Reasons the link layer drops a well-formed packet for (see common.wire.link).
LINK_REASONS = (
    "wrong_side", "from_future", "too_old", "out_of_range", "duplicate", "stale",
    "late", "buffer_full", "internal_error", "session_busy", "conflict", "pre_reset",
)
REASONS = DECODE_REASONS + LINK_REASONS


class Side(enum.IntEnum):
    MASTER = 1
    SLAVE = 2

    @property
    def peer(self) -> "Side":
        return Side.SLAVE if self is Side.MASTER else Side.MASTER


_SIDES = {1: Side.MASTER, 2: Side.SLAVE}


@dataclass(frozen=True, slots=True)
class StatePacket:
    side: Side
    # u32 on the wire: encode() keeps the low 32 bits, so senders may just count up
    seq: int
    sample_index: int
    sample_time_ns: int
    # (chi, chi_dot), 6 floats
    x: tuple[float, ...]
    # FLAG_* bits; encode() sets/clears FLAG_TAG itself
    flags: int = 0
    # u32 nonce, new at each sender start; lets a receiver tell a restart from a replay
    session: int = 0
    # the force channel (version 2): interaction force (3), wave variable (x, y), and the
    # cumulative energy input at the sender's port (J)
    force: tuple[float, ...] = _ZERO3
    wave: tuple[float, ...] = _ZERO2
    energy_j: float = 0.0

    @property
    def safe_state(self) -> bool:
        return bool(self.flags & FLAG_SAFE_STATE)


class PacketError(Exception):
    """A received byte string is not a valid state packet; ``reason`` is in DECODE_REASONS."""

    def __init__(self, reason: str):
        self.reason = reason
        super().__init__(reason)


def _check_key(key: bytes | None) -> bytes | None:
    if key is None:
        return None
    if not isinstance(key, (bytes, bytearray)):
        raise ConfigError("key", f"must be bytes, got {type(key).__name__}")
    if len(key) < MIN_KEY_SIZE:
        raise ConfigError("key", f"must be at least {MIN_KEY_SIZE} bytes, got {len(key)}")
    return bytes(key)


class Codec:
    """Encoder/decoder bound to one key (None: no tag sent, tags refused)."""

    __slots__ = ("key",)

    def __init__(self, key: bytes | None = None):
        self.key = _check_key(key)

    def encode(self, pkt: StatePacket) -> bytes:
        return self.encode_fields(pkt.side, pkt.seq, pkt.session, pkt.sample_index, pkt.sample_time_ns,
                                  pkt.x, pkt.flags, pkt, pkt.force, pkt.wave, pkt.energy_j)

    def encode_fields(self, side: int, seq: int, session: int, sample_index: int, sample_time_ns: int,
                      x, flags: int = 0, _pkt=None, force=_ZERO3, wave=_ZERO2, energy_j: float = 0.0) -> bytes:
        """``encode(StatePacket(side, seq, sample_index, sample_time_ns, x, flags, session,
        force, wave, energy_j))`` without building the packet object."""
        key = self.key
        flags = (flags & ~FLAG_TAG) | (FLAG_TAG if key is not None else 0)
        try:
            x0, x1, x2, x3, x4, x5 = x
            f0, f1, f2 = force
            w0, w1 = wave
            body = _BODY.pack(MAGIC, VERSION, side, flags, seq & 0xFFFFFFFF, session & 0xFFFFFFFF,
                              sample_index, sample_time_ns, x0, x1, x2, x3, x4, x5, f0, f1, f2, w0, w1, energy_j)
        except (struct.error, TypeError, ValueError) as exc:
            what = _pkt if _pkt is not None else StatePacket(side, seq, sample_index, sample_time_ns, x, flags,
                                                              session, force, wave, energy_j)
            raise ValueError(f"cannot encode {what!r}: {exc}") from None
        data = body + _CRC.pack(zlib.crc32(body))
        if key is not None:
            data += hmac.digest(key, data, "sha256")[:TAG_SIZE]
        return data

    def decode(self, data: bytes) -> StatePacket:
        """The packet in ``data``; raises PacketError(reason) and nothing else."""
        return StatePacket(*self.decode_fields(data))

    def decode_fields(self, data: bytes) -> tuple:
        """``decode`` as the tuple of StatePacket's fields in order (side, seq,
        sample_index, sample_time_ns, x, flags, session, force, wave, energy_j), without
        the packet object."""
        try:
            n = len(data)
            if n < HEADER_SIZE:
                raise PacketError("short")
            magic, version = _HEAD.unpack_from(data)
        except PacketError:
            raise
        except Exception:  # no len(), no buffer protocol, ...
            raise PacketError("not_bytes") from None
        if magic != MAGIC:
            raise PacketError("bad_magic")
        if version != VERSION:
            raise PacketError("bad_version")
        if n < PACKET_SIZE:
            raise PacketError("short")
        (magic, version, side, flags, seq, session, j, t_ns,
         x0, x1, x2, x3, x4, x5, f0, f1, f2, w0, w1, e, crc) = _LAYOUT.unpack_from(data)
        tagged = flags & FLAG_TAG
        expected = TAGGED_PACKET_SIZE if tagged else PACKET_SIZE
        if n != expected:
            raise PacketError("short" if n < expected else "long")
        data = bytes(data)  # bytearray/memoryview -> bytes (no-op for bytes)
        if zlib.crc32(data[:CRC_OFFSET]) != crc:
            raise PacketError("bad_crc")
        side_enum = _SIDES.get(side)
        if side_enum is None:
            raise PacketError("bad_side")
        key = self.key
        if key is not None:
            if not tagged:
                raise PacketError("missing_tag")
            tag = hmac.digest(key, data[:PACKET_SIZE], "sha256")[:TAG_SIZE]
            if not hmac.compare_digest(tag, data[PACKET_SIZE:]):
                raise PacketError("bad_tag")
        elif tagged:
            raise PacketError("unexpected_tag")
        # x * 0 is 0.0 for finite x and NaN for inf/NaN (no overflow for huge finite x)
        if (x0 * 0.0 + x1 * 0.0 + x2 * 0.0 + x3 * 0.0 + x4 * 0.0 + x5 * 0.0 + f0 * 0.0 + f1 * 0.0 + f2 * 0.0
                + w0 * 0.0 + w1 * 0.0 + e * 0.0) != 0.0:
            raise PacketError("non_finite")
        return side_enum, seq, j, t_ns, (x0, x1, x2, x3, x4, x5), flags, session, (f0, f1, f2), (w0, w1), e


_PLAIN = Codec(None)


def encode(pkt: StatePacket, key: bytes | None = None) -> bytes:
    return (_PLAIN if key is None else Codec(key)).encode(pkt)


def decode(data: bytes, key: bytes | None = None) -> StatePacket:
    """Raises PacketError(reason) for any input that is not a valid packet, nothing else."""
    return (_PLAIN if key is None else Codec(key)).decode(data)


def key_from_env_or_config(value: str | None, env_var: str = "BILATERAL_KEY",
                           environ: Mapping[str, str] | None = None) -> bytes | None:
    """The shared HMAC key: ``value`` (from the config) if set, else ``$env_var``, else None.

    Text ``hex:<hex digits>`` is decoded as hex; any other text is used as UTF-8.
    Keys shorter than 16 bytes are refused (ConfigError). ``environ`` defaults to os.environ.
    """
    field = "realtime.key"  # the config field the value comes from
    if not value:
        env = os.environ if environ is None else environ
        value = env.get(env_var) or None
        field = env_var
        if value is None:
            return None
    if value.startswith("hex:"):
        try:
            key = bytes.fromhex(value[4:])
        except ValueError:
            raise ConfigError(field, "hex: key is not valid hex") from None
    else:
        key = value.encode("utf-8")
    if len(key) < MIN_KEY_SIZE:
        raise ConfigError(field, f"must be at least {MIN_KEY_SIZE} bytes, got {len(key)}")
    return key
