"""Wire format of the state packet: one per control step per side.

All fields little-endian, no padding. 172 bytes, or 188 with the auth tag (version 3;
version 2 was bytes 0..127 of this table with the CRC at 128: 132 bytes, no model; version 1
was bytes 0..79 with the CRC at 80: 84 bytes, no force channel).

======  ====  =======  ==========================================================
offset  size  type     field
======  ====  =======  ==========================================================
0       4     bytes    magic ``b"BLT1"`` (0x42 0x4C 0x54 0x31): the protocol
                       identifier, the same in every version; it carries no version
4       1     u8       version = 3, the packet's only version field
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
128     40    5 x f64  model: the slave's estimate of what it touches (model-mediated
                       architecture): the surface's unit normal n (x, y, into it),
                       its offset c = n . p on it (m), stiffness (N/m), damping
                       (N s/m); all 0 with no model (stiffness 0) and from the master
168     4     u32      CRC-32 (zlib / IEEE 802.3, as ``zlib.crc32``) of bytes 0..167
172     16    bytes    only if flags bit 0: HMAC-SHA256(key, bytes 0..171)
                       truncated to its first 16 bytes
======  ====  =======  ==========================================================

Header: the magic names the protocol, not a version, and stays the same when the layout
changes; the version byte alone says which layout follows. So a receiver tells a packet of
another version of this protocol (``bad_version``) from foreign traffic (``bad_magic``): a
version-1 or version-2 packet has this magic and its own version and is counted as
``bad_version``. (The magic's
ASCII "1" is part of the identifier, not a version number: changing the identifier with each
version would make the packets of the previous version look foreign.)

A receiver checks, in this order, and rejects with the first failing reason:
length >= 8 (``short``), magic (``bad_magic``), version (``bad_version``),
exact length for the TAG flag (``short``/``long``), CRC (``bad_crc``), side
(``bad_side``), tag (``missing_tag`` with a key and no tag, ``unexpected_tag``
with a tag and no key, ``bad_tag``), all seventeen values finite (``non_finite``).
The CRC catches every single-bit error; the HMAC guards against forgery
(the CRC alone does not). Replays are the link layer's job (``common.wire.link``).

The fields after the version are declared once, in ``FIELDS``; the struct layouts, the
offsets (``OFFSETS``), ``StatePacket`` and the argument and tuple order of
``Codec.encode_fields`` / ``Codec.decode_fields`` (``FIELD_NAMES``) are derived from it.
"""
from __future__ import annotations

import dataclasses
import enum
import hmac
import linecache
import os
import struct
import zlib
from collections.abc import Mapping

from common.errors import ConfigError

MAGIC = b"BLT1"  # the protocol identifier, not a version (module docstring, "Header")
VERSION = 3
FLAG_TAG = 0x0001
FLAG_SAFE_STATE = 0x0002
TAG_SIZE = 16  # bytes of HMAC-SHA256 kept
MIN_KEY_SIZE = 16  # bytes
_ZERO3 = (0.0, 0.0, 0.0)
_ZERO2 = (0.0, 0.0)
_ZERO5 = (0.0, 0.0, 0.0, 0.0, 0.0)
REQUIRED = dataclasses.MISSING  # a field without a default

# The fields after the magic and the version, in wire order: (name, struct format, default).
# "<n>d" is a tuple of n floats; every float must be finite (else "non_finite"); a u32 ("I")
# is sent modulo 2^32. StatePacket, encode_fields and decode_fields take the fields without a
# default first, then those with one, each group in this order (FIELD_NAMES). A new field is
# one line here, at the end and with a default (the other offsets stay, and positional callers
# of StatePacket keep working), plus a row in the docstring table, a new VERSION and its use.
FIELDS = (
    ("side", "B", REQUIRED),  # Side; anything but 1 or 2 is "bad_side"
    ("flags", "H", 0),  # FLAG_* bits; encode sets or clears FLAG_TAG itself
    ("seq", "I", REQUIRED),  # senders may just count up: the low 32 bits are sent
    ("session", "I", 0),  # nonce, new at each sender start: a restart, not a replay
    ("sample_index", "Q", REQUIRED),
    ("sample_time_ns", "q", REQUIRED),  # ns, the sender's clock
    ("x", "6d", REQUIRED),  # (chi, chi_dot): m, m, rad, m/s, m/s, rad/s
    ("force", "3d", _ZERO3),  # interaction force: N, N, N m
    ("wave", "2d", _ZERO2),  # wave variable (x, y)
    ("energy_j", "d", 0.0),  # cumulative energy input at the sender's port, J
    ("model", "5d", _ZERO5),  # the slave's surface model: n_x, n_y, offset m, N/m, N s/m
)


def _width(fmt: str) -> int:
    """Values in a field: n for "<n>d", else 1."""
    return int(fmt[:-1]) if len(fmt) > 1 else 1


# StatePacket's field order, the order of every field tuple: required first, then defaulted
FIELD_NAMES = tuple([n for n, _, d in FIELDS if d is REQUIRED] + [n for n, _, d in FIELDS if d is not REQUIRED])
_BODY = struct.Struct("<4sB" + "".join(f for _, f, _ in FIELDS))  # the bytes the CRC covers
_LAYOUT = struct.Struct(_BODY.format + "I")  # everything up to and including the CRC
_HEAD = struct.Struct("<4sB")  # magic and version: checked before the length
_CRC = struct.Struct("<I")
# byte offset of each field
OFFSETS = {n: struct.calcsize("<4sB" + "".join(f for _, f, _ in FIELDS[:i])) for i, (n, _, _) in enumerate(FIELDS)}
CRC_OFFSET = _BODY.size  # 168
PACKET_SIZE = _LAYOUT.size  # 172
TAGGED_PACKET_SIZE = PACKET_SIZE + TAG_SIZE  # 188
HEADER_SIZE = 8  # magic, version, side, flags: anything shorter is "short"
assert CRC_OFFSET == PACKET_SIZE - 4 and {"side", "flags"} <= set(OFFSETS)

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
    """The sender of a packet: 1 master, 2 slave."""

    MASTER = 1
    SLAVE = 2

    @property
    def peer(self) -> "Side":
        """The other side."""
        return Side.SLAVE if self is Side.MASTER else Side.MASTER


_SIDES = {1: Side.MASTER, 2: Side.SLAVE}


def _annotation(name: str, fmt: str) -> str:
    if name == "side":
        return "Side"
    return "tuple[float, ...]" if _width(fmt) > 1 else ("float" if fmt == "d" else "int")


class _StatePacketBase:
    """One state packet, decoded: ``StatePacket(side, seq, sample_index, sample_time_ns, x,
    flags=0, session=0, force=(0.0, 0.0, 0.0), wave=(0.0, 0.0), energy_j=0.0, model=(0.0,) * 5)``, a frozen
    dataclass whose fields are made from ``FIELDS`` (order: ``FIELD_NAMES``).

    Parameters
    ----------
    side : Side
        The sender.
    seq : int
        Sequence number, +1 per packet sent; u32 on the wire (the low 32 bits are sent).
    sample_index : int
        Control step j of the sample (u64).
    sample_time_ns : int
        Time of the sample on the sender's clock, ns (i64).
    x : tuple of 6 float
        X = (chi, chi_dot): task position (m, m, rad), then velocity (m/s, m/s, rad/s).
    flags : int
        ``FLAG_*`` bits; ``Codec.encode`` sets or clears ``FLAG_TAG`` itself.
    session : int
        The sender's session nonce (u32), new at each start and reset; 0: none.
    force : tuple of 3 float
        The sender's interaction force (N, N, N m): the slave's F_e, the master's F_h.
    wave : tuple of 2 float
        The wave variable (x, y) the sender transmits (0 unless the architecture is wave).
    energy_j : float
        The sender's cumulative energy input at its port, J.
    model : tuple of 5 float
        The slave's surface model (n_x, n_y, offset m, stiffness N/m, damping N s/m); zeros
        without one (model-mediated architecture only).
    """

    __slots__ = ()

    @property
    def safe_state(self) -> bool:
        """The sender reports it is in its safe state (``FLAG_SAFE_STATE``)."""
        return bool(self.flags & FLAG_SAFE_STATE)


_BY_NAME = {n: (f, d) for n, f, d in FIELDS}
StatePacket = dataclasses.make_dataclass(
    "StatePacket",
    [(n, _annotation(n, f)) if d is REQUIRED else (n, _annotation(n, f), dataclasses.field(default=d))
     for n, (f, d) in ((n, _BY_NAME[n]) for n in FIELD_NAMES)],
    bases=(_StatePacketBase,), namespace={"__module__": __name__, "__doc__": _StatePacketBase.__doc__},
    frozen=True, slots=True)


class PacketError(Exception):
    """A received byte string is not a valid state packet.

    Parameters
    ----------
    reason : str
        Why, one of ``DECODE_REASONS``.
    """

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


# ----------------------------------------------------------------- the hot path, from FIELDS
# encode, encode_fields and decode_fields are written out from FIELDS at import (as dataclasses
# writes __init__): one struct call and no loop per packet, as fast as hand-written code
# (common/tools/bench/BENCHMARKS.md, "Wire: link, packets, sender, limiter").
# The checks are the text below; only the field lists are filled in. GENERATED_SOURCE holds
# the result, and tracebacks show its lines.

_ENCODE = '''\
def encode(self, pkt):
    return self.encode_fields({attributes})


def encode_fields(self, {params}):
    key = self.key
    flags = (flags & ~FLAG_TAG) | (FLAG_TAG if key is not None else 0)
    try:
{split}        body = _BODY.pack(MAGIC, VERSION, {packed})
    except (struct.error, TypeError, ValueError) as exc:
        raise ValueError(f"cannot encode {{StatePacket({names})!r}}: {{exc}}") from None
    data = body + _CRC.pack(zlib.crc32(body))
    if key is not None:
        data += hmac.digest(key, data, "sha256")[:TAG_SIZE]
    return data
'''

_DECODE = '''\
def decode_fields(self, data):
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
    (magic, version, {unpacked}, crc) = _LAYOUT.unpack_from(data)
    tagged = flags & FLAG_TAG
    expected = TAGGED_PACKET_SIZE if tagged else PACKET_SIZE
    if n != expected:
        raise PacketError("short" if n < expected else "long")
    data = bytes(data)  # bytearray/memoryview -> bytes (no-op for bytes)
    if zlib.crc32(data[:CRC_OFFSET]) != crc:
        raise PacketError("bad_crc")
    side = _SIDES.get(side)
    if side is None:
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
    # v * 0.0 is 0.0 for finite v and NaN for inf/NaN (no overflow for huge finite v)
    if ({finite}) != 0.0:
        raise PacketError("non_finite")
    return {fields}
'''


def _generated_source() -> str:
    def values(name, fmt):  # the names of a field's values in the generated code
        return [f"{name}_{i}" for i in range(_width(fmt))] if _width(fmt) > 1 else [name]

    params = ", ".join(n if _BY_NAME[n][1] is REQUIRED else f"{n}=_DEFAULT_{n}" for n in FIELD_NAMES)
    split = "".join(f"        {', '.join(values(n, f))} = {n}\n" for n, f, _ in FIELDS if _width(f) > 1)
    packed = ", ".join(f"{n} & 0xFFFFFFFF" if f == "I" else ", ".join(values(n, f)) for n, f, _ in FIELDS)
    unpacked = ", ".join(v for n, f, _ in FIELDS for v in values(n, f))
    finite = " + ".join(f"{v} * 0.0" for n, f, _ in FIELDS if f.endswith("d") for v in values(n, f))
    fields = ", ".join(f"({', '.join(values(n, _BY_NAME[n][0]))})" if _width(_BY_NAME[n][0]) > 1 else n
                       for n in FIELD_NAMES)
    attributes = ", ".join(f"pkt.{n}" for n in FIELD_NAMES)  # plain loads: faster than attrgetter + a * call
    return (_ENCODE.format(attributes=attributes, params=params, split=split, packed=packed,
                           names=", ".join(FIELD_NAMES))
            + "\n\n" + _DECODE.format(unpacked=unpacked, finite=finite, fields=fields))


GENERATED_SOURCE = _generated_source()
GENERATED_FILENAME = _FILENAME = f"<{__name__} generated from FIELDS>"  # tracebacks and profiles
linecache.cache[_FILENAME] = (len(GENERATED_SOURCE), None, GENERATED_SOURCE.splitlines(True), _FILENAME)
_generated: dict = {}
exec(compile(GENERATED_SOURCE, _FILENAME, "exec"),  # noqa: S102 - our own text, from FIELDS
     globals() | {f"_DEFAULT_{n}": d for n, _, d in FIELDS if d is not REQUIRED}, _generated)


class Codec:
    """Encoder and decoder of state packets, bound to one key.

    Parameters
    ----------
    key : bytes or None
        The shared HMAC-SHA256 key, at least ``MIN_KEY_SIZE`` (16) bytes: packets are sent
        with a tag and received only with a valid one. None: no tag sent, tags refused.

    Raises
    ------
    ConfigError
        The key is not bytes or is too short.
    """

    __slots__ = ("key",)

    def __init__(self, key: bytes | None = None):
        self.key = _check_key(key)

    encode = _generated["encode"]
    encode.__qualname__ = "Codec.encode"
    encode.__doc__ = """The bytes of a packet.

        Parameters
        ----------
        pkt : StatePacket
            The packet. Its ``FLAG_TAG`` bit is set (with a key) or cleared (without).

        Returns
        -------
        bytes
            ``PACKET_SIZE`` (172) bytes, ``TAGGED_PACKET_SIZE`` (188) with a key.

        Raises
        ------
        ValueError
            A field does not fit its wire type (a negative index, a time beyond i64, not 6
            values in ``x`` ...).
        """

    encode_fields = _generated["encode_fields"]
    encode_fields.__qualname__ = "Codec.encode_fields"
    encode_fields.__doc__ = """``encode(StatePacket(...))`` without building the packet object.

        Parameters
        ----------
        side, seq, sample_index, sample_time_ns, x, flags, session, force, wave, energy_j
            The fields of ``StatePacket`` (``FIELD_NAMES``), in its order and with its
            defaults: ``Side``, u32, u64, ns (i64), 6 floats (m, m, rad, m/s, m/s, rad/s),
            ``FLAG_*`` bits, u32 nonce, 3 floats (N, N, N m), 2 floats, J.

        Returns
        -------
        bytes
            The same bytes as ``encode`` (and its ``ValueError``).
        """

    def decode(self, data: bytes) -> StatePacket:
        """The packet in a received byte string.

        Parameters
        ----------
        data : bytes-like
            The payload as received (bytes, bytearray or memoryview).

        Returns
        -------
        StatePacket
            The packet, ``side`` a ``Side``.

        Raises
        ------
        PacketError
            For anything that is not a valid packet for this codec's key, and nothing else;
            ``reason`` says why (module docstring).
        """
        return StatePacket(*self.decode_fields(data))

    decode_fields = _generated["decode_fields"]
    decode_fields.__qualname__ = "Codec.decode_fields"
    decode_fields.__doc__ = """``decode`` without the packet object.

        Parameters
        ----------
        data : bytes-like
            The payload as received.

        Returns
        -------
        tuple
            ``StatePacket``'s fields in its order (``FIELD_NAMES``): side (``Side``), seq,
            sample_index, sample_time_ns (ns), x (6 floats), flags, session, force
            (3 floats, N), wave (2 floats), energy_j (J).

        Raises
        ------
        PacketError
            As ``decode``.
        """


del _generated

_PLAIN = Codec(None)


def encode(pkt: StatePacket, key: bytes | None = None) -> bytes:
    """``Codec(key).encode(pkt)``.

    Parameters
    ----------
    pkt : StatePacket
        The packet.
    key : bytes or None
        The HMAC key; None: no tag.

    Returns
    -------
    bytes
        172 bytes, 188 with a key.
    """
    return (_PLAIN if key is None else Codec(key)).encode(pkt)


def decode(data: bytes, key: bytes | None = None) -> StatePacket:
    """``Codec(key).decode(data)``.

    Parameters
    ----------
    data : bytes-like
        The payload as received.
    key : bytes or None
        The HMAC key; None: tagged packets are refused.

    Returns
    -------
    StatePacket
        The packet.

    Raises
    ------
    PacketError
        For any input that is not a valid packet, and nothing else.
    """
    return (_PLAIN if key is None else Codec(key)).decode(data)


def key_from_env_or_config(value: str | None, env_var: str = "BILATERAL_KEY",
                           environ: Mapping[str, str] | None = None) -> bytes | None:
    """The shared HMAC key, from the config or the environment.

    Parameters
    ----------
    value : str or None
        The config's ``realtime.key``; used if set. Text ``hex:<hex digits>`` is decoded
        as hex; any other text is used as UTF-8.
    env_var : str
        The environment variable read when ``value`` is empty.
    environ : Mapping or None
        The environment; None: ``os.environ``.

    Returns
    -------
    bytes or None
        The key; None if neither gives one.

    Raises
    ------
    ConfigError
        Invalid hex, or a key shorter than ``MIN_KEY_SIZE`` (16) bytes.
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
