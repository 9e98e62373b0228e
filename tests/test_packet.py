"""State packet wire format: layout, every rejection reason, fuzzing."""
from __future__ import annotations

import dataclasses
import hashlib
import hmac
import inspect
import math
import re
import struct
import zlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.errors import ConfigError
from common.wire import packet as P
from common.wire.packet import (
    DECODE_REASONS,
    FLAG_SAFE_STATE,
    FLAG_TAG,
    PACKET_SIZE,
    REASONS,
    TAGGED_PACKET_SIZE,
    Codec,
    PacketError,
    Side,
    StatePacket,
    decode,
    encode,
    key_from_env_or_config,
)

KEY = b"0123456789abcdef0123456789abcdef"
OTHER_KEY = b"fedcba9876543210fedcba9876543210"
X = (0.5, -1.25, 3.0e-3, 1e-300, -7.5, 123456.789)


def pkt(**kw) -> StatePacket:
    base = dict(side=Side.SLAVE, seq=7, sample_index=1234, sample_time_ns=1_234_000_000, x=X)
    base.update(kw)
    return StatePacket(**base)


F = (1.5, -20.25, 0.125)
WAVE = (3.5, -0.75)


def hand_built(side=2, flags=0, seq=7, session=0, j=1234, t_ns=1_234_000_000, x=X, magic=b"BLT1",
               version=3, key=None, crc_delta=0, force=(0.0, 0.0, 0.0), wave=(0.0, 0.0), energy_j=0.0,
               model=(0.0,) * 5, v1=False, v2=False) -> bytes:
    """Bytes per the docstring table, independent of the codec (``v1``: the 84-byte
    version-1 layout, without the force channel; ``v2``: the 132-byte version-2 one, without
    the model)."""
    if key is not None:
        flags |= 1
    body = (magic + struct.pack("<B", version) + struct.pack("<B", side) + struct.pack("<H", flags)
            + struct.pack("<I", seq) + struct.pack("<I", session) + struct.pack("<Q", j)
            + struct.pack("<q", t_ns) + struct.pack("<6d", *x))
    if not v1:
        body += struct.pack("<3d", *force) + struct.pack("<2d", *wave) + struct.pack("<d", energy_j)
    if not (v1 or v2):
        body += struct.pack("<5d", *model)
    assert len(body) == (80 if v1 else 128 if v2 else 168)
    data = body + struct.pack("<I", (zlib.crc32(body) + crc_delta) & 0xFFFFFFFF)
    if key is not None:
        data += hmac.new(key, data, hashlib.sha256).digest()[:16]
    return data


# ------------------------------------------------------------------ round trip, layout
@pytest.mark.parametrize("key", [None, KEY])
def test_round_trip(key):
    p = pkt(flags=FLAG_SAFE_STATE, session=0xDEADBEEF)
    data = encode(p, key)
    assert len(data) == (PACKET_SIZE if key is None else TAGGED_PACKET_SIZE)
    q = decode(data, key)
    expected_flags = FLAG_SAFE_STATE | (FLAG_TAG if key else 0)
    assert q == StatePacket(p.side, p.seq, p.sample_index, p.sample_time_ns, p.x, expected_flags, p.session)
    assert q.safe_state and isinstance(q.side, Side)
    assert Codec(key).decode(Codec(key).encode(p)) == q


def test_hand_built_bytes_decode_per_documented_table():
    data = hand_built(side=1, flags=FLAG_SAFE_STATE, seq=0xFFFFFFFF, session=42, j=2**64 - 1,
                      t_ns=-(2**63), x=X)
    q = decode(data)
    assert (q.side, q.flags, q.seq, q.session, q.sample_index, q.sample_time_ns, q.x) == \
        (Side.MASTER, FLAG_SAFE_STATE, 0xFFFFFFFF, 42, 2**64 - 1, -(2**63), X)
    assert decode(hand_built(key=KEY), KEY).x == X
    q = decode(hand_built(force=F, wave=WAVE, energy_j=2.5, model=(0.6, 0.8, 2.8, 1e4, 50.0)))
    assert (q.force, q.wave, q.energy_j, q.model) == (F, WAVE, 2.5, (0.6, 0.8, 2.8, 1e4, 50.0))


@pytest.mark.parametrize("key", [None, KEY])
def test_older_versions_are_bad_version(key):
    """A version-1 sender (84 bytes, no force channel) or a version-2 one (132 bytes, no model)
    is rejected by its version, not its length."""
    for old in (hand_built(version=1, v1=True, key=key), hand_built(version=2, v2=True, key=key)):
        with pytest.raises(PacketError) as info:
            decode(old, key)
        assert info.value.reason == "bad_version"


def test_force_channel_round_trip_and_non_finite():
    p = pkt(force=F, wave=WAVE, energy_j=0.75)
    assert decode(encode(p)) == p
    assert encode(p) == hand_built(force=F, wave=WAVE, energy_j=0.75)
    for bad in (dict(force=(0.0, math.inf, 0.0)), dict(wave=(math.nan, 0.0)), dict(energy_j=math.nan),
                dict(model=(1.0, 0.0, 2.8, math.inf, 0.0))):
        with pytest.raises(PacketError) as info:
            decode(hand_built(**bad))
        assert info.value.reason == "non_finite"


@pytest.mark.parametrize("key", [None, KEY])
def test_encode_matches_hand_built_bytes(key):
    assert encode(pkt(session=9), key) == hand_built(session=9, key=key)


def test_docstring_table_is_contiguous_and_matches_sizes():
    rows = re.findall(r"^(\d+)\s+(\d+)\s+(\S+(?: x f64)?)\s+\S", P.__doc__, re.M)
    offsets = [(int(o), int(s)) for o, s, _ in rows]
    assert offsets[0] == (0, 4)
    for (o1, s1), (o2, _) in zip(offsets, offsets[1:]):
        assert o2 == o1 + s1
    assert offsets[-2][0] + offsets[-2][1] == PACKET_SIZE  # CRC ends the base packet
    assert offsets[-1][0] + offsets[-1][1] == TAGGED_PACKET_SIZE
    assert P.CRC_OFFSET == offsets[-2][0]


def test_docstring_table_offsets_are_those_of_the_field_declaration():
    rows = re.findall(r"^(\d+)\s+(\d+)\s+(\S+(?: x f64)?)\s+\S", P.__doc__, re.M)
    # magic, version, the declared fields in wire order, CRC, tag
    assert [int(o) for o, _, _ in rows[2:-2]] == [P.OFFSETS[n] for n, _, _ in P.FIELDS]
    assert [int(s) for _, s, _ in rows[2:-2]] == [struct.calcsize("<" + f) for _, f, _ in P.FIELDS]


ORDER = ("side", "seq", "sample_index", "sample_time_ns", "x", "flags", "session", "force", "wave", "energy_j", "model")


def test_one_field_order_everywhere():
    """StatePacket's order is the order of encode_fields' arguments and decode_fields' tuple;
    it is the declaration's required fields, then the defaulted ones, each in wire order."""
    assert P.FIELD_NAMES == ORDER
    assert tuple(f.name for f in dataclasses.fields(StatePacket)) == ORDER
    params = list(inspect.signature(Codec.encode_fields).parameters.values())[1:]
    assert tuple(p.name for p in params) == ORDER
    defaults = {f.name: f.default for f in dataclasses.fields(StatePacket)}
    for p in params:
        assert (p.default is inspect.Parameter.empty) == (defaults[p.name] is dataclasses.MISSING)
        if p.default is not inspect.Parameter.empty:
            assert p.default == defaults[p.name]
    q = pkt(flags=FLAG_SAFE_STATE, session=5, force=F, wave=WAVE, energy_j=2.0)
    values = tuple(getattr(q, n) for n in ORDER)
    assert Codec().encode_fields(*values) == encode(q) == hand_built(flags=FLAG_SAFE_STATE, session=5, force=F,
                                                                      wave=WAVE, energy_j=2.0)
    assert Codec().decode_fields(encode(q)) == values


def test_encode_error_names_the_packet_in_field_order():
    with pytest.raises(ValueError, match=r"StatePacket\(side=2, seq=7, sample_index=-1, .*session=9"):
        Codec().encode_fields(2, 7, -1, 0, X, 0, 9)


def test_magic_is_the_protocol_not_a_version():
    """The same magic in every version: a version-1 packet is another version of this protocol
    (bad_version), not foreign traffic (bad_magic)."""
    assert P.MAGIC == b"BLT1" and P.VERSION == 3
    assert hand_built(version=1, v1=True)[:4] == encode(pkt())[:4] == P.MAGIC


def test_seq_and_session_wrap_to_u32_and_bad_fields_raise_value_error():
    assert decode(encode(pkt(seq=2**32 + 5, session=2**32 + 1))).seq == 5
    with pytest.raises(ValueError):
        encode(pkt(sample_index=-1))
    with pytest.raises(ValueError):
        encode(pkt(x=(1.0, 2.0)))
    with pytest.raises(ValueError):
        encode(pkt(sample_time_ns=2**63))


def test_buffer_types_accepted():
    data = encode(pkt())
    assert decode(bytearray(data)) == decode(memoryview(data)) == decode(data)


# ------------------------------------------------------------------ every reason
def _flip(data: bytes, bit: int) -> bytes:
    b = bytearray(data)
    b[bit // 8] ^= 1 << (bit % 8)
    return bytes(b)


REASON_CASES = {
    "not_bytes": lambda: (None, None),
    "short": lambda: (encode(pkt())[:-1], None),
    "long": lambda: (encode(pkt()) + b"\0", None),
    "bad_magic": lambda: (hand_built(magic=b"BLT2"), None),
    "bad_version": lambda: (hand_built(version=4), None),
    "bad_crc": lambda: (hand_built(crc_delta=1), None),
    "bad_side": lambda: (hand_built(side=3), None),
    "missing_tag": lambda: (encode(pkt()), KEY),
    "unexpected_tag": lambda: (encode(pkt(), KEY), None),
    "bad_tag": lambda: (encode(pkt(), OTHER_KEY), KEY),
    "non_finite": lambda: (hand_built(x=(0, 0, math.nan, 0, 0, 0)), None),
}


@pytest.mark.parametrize("reason", DECODE_REASONS)
def test_every_decode_reason_is_reachable(reason):
    data, key = REASON_CASES[reason]()
    with pytest.raises(PacketError) as info:
        decode(data, key)
    assert info.value.reason == reason
    assert reason in REASONS


def test_reason_cases_cover_all_decode_reasons():
    assert set(REASON_CASES) == set(DECODE_REASONS)


@pytest.mark.parametrize("bad", [None, "text", 5, [1, 2, 3], object(), b"", 3.0])
def test_non_bytes_inputs_raise_packet_error(bad):
    with pytest.raises(PacketError):
        decode(bad)


@pytest.mark.parametrize("pos", range(6))
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_any_position(pos, value):
    x = [0.0] * 6
    x[pos] = value
    for key in (None, KEY):
        with pytest.raises(PacketError) as info:
            decode(encode(pkt(x=tuple(x)), key), key)
        assert info.value.reason == "non_finite"


def test_wrong_key_is_bad_tag_and_tag_bytes_checked():
    data = encode(pkt(), KEY)
    with pytest.raises(PacketError, match="bad_tag"):
        decode(data, OTHER_KEY)
    with pytest.raises(PacketError, match="bad_tag"):
        decode(data[:-1] + bytes([data[-1] ^ 1]), KEY)


@pytest.mark.parametrize("key", [None, KEY])
def test_every_single_bit_flip_is_rejected(key):
    data = encode(pkt(), key)
    for bit in range(len(data) * 8):
        with pytest.raises(PacketError):
            decode(_flip(data, bit), key)


@pytest.mark.parametrize("key", [None, KEY])
def test_every_truncation_is_short(key):
    data = encode(pkt(), key)
    for n in range(len(data)):
        with pytest.raises(PacketError) as info:
            decode(data[:n], key)
        assert info.value.reason == "short"


# ------------------------------------------------------------------ property tests
finite = st.floats(allow_nan=False, allow_infinity=False)
packets = st.builds(
    StatePacket,
    side=st.sampled_from(list(Side)),
    seq=st.integers(0, 2**32 - 1),
    sample_index=st.integers(0, 2**64 - 1),
    sample_time_ns=st.integers(-(2**63), 2**63 - 1),
    x=st.tuples(finite, finite, finite, finite, finite, finite),
    flags=st.integers(0, 0xFFFF).map(lambda f: f & ~FLAG_TAG),
    session=st.integers(0, 2**32 - 1),
)
keys = st.sampled_from([None, KEY])


@given(packets, keys)
def test_property_round_trip_any_fields(p, key):
    q = decode(encode(p, key), key)
    assert q.x == p.x and q.seq == p.seq and q.sample_index == p.sample_index
    assert q.sample_time_ns == p.sample_time_ns and q.session == p.session
    assert q.flags == p.flags | (FLAG_TAG if key else 0)


@given(st.binary(max_size=300), keys)
@settings(max_examples=500)
def test_property_arbitrary_bytes_only_packet_error(data, key):
    try:
        decode(data, key)
    except PacketError as exc:
        assert exc.reason in DECODE_REASONS


@given(packets, keys, st.data())
def test_property_bit_flips_and_truncations_rejected(p, key, data):
    raw = encode(p, key)
    bit = data.draw(st.integers(0, len(raw) * 8 - 1))
    with pytest.raises(PacketError):
        decode(_flip(raw, bit), key)
    n = data.draw(st.integers(0, len(raw) - 1))
    with pytest.raises(PacketError):
        decode(raw[:n], key)


@given(packets, keys, st.integers(0, 255).filter(lambda v: v != P.VERSION))
def test_property_wrong_version_rejected(p, key, version):
    raw = bytearray(encode(p, key))
    raw[4] = version
    with pytest.raises(PacketError) as info:
        decode(bytes(raw), key)
    assert info.value.reason == "bad_version"


@given(packets, keys, st.data())
def test_property_non_finite_rejected(p, key, data):
    x = list(p.x)
    x[data.draw(st.integers(0, 5))] = data.draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    with pytest.raises(PacketError) as info:
        decode(encode(StatePacket(p.side, p.seq, p.sample_index, p.sample_time_ns, tuple(x)), key), key)
    assert info.value.reason == "non_finite"


@given(packets, st.binary(min_size=16, max_size=16), st.binary(min_size=1, max_size=40))
def test_property_garbage_tag_or_tail_rejected(p, tag, tail):
    raw = encode(p, KEY)
    if tag != raw[PACKET_SIZE:]:
        with pytest.raises(PacketError, match="bad_tag"):
            decode(raw[:PACKET_SIZE] + tag, KEY)
    with pytest.raises(PacketError, match="long"):
        decode(raw + tail, KEY)


# ------------------------------------------------------------------ keys
def test_key_from_config_env_and_hex():
    assert key_from_env_or_config(None, environ={}) is None
    assert key_from_env_or_config("", environ={}) is None
    assert key_from_env_or_config("a-long-enough-secret", environ={}) == b"a-long-enough-secret"
    assert key_from_env_or_config(None, environ={"BILATERAL_KEY": "x" * 16}) == b"x" * 16
    assert key_from_env_or_config("c" * 16, environ={"BILATERAL_KEY": "e" * 16}) == b"c" * 16
    assert key_from_env_or_config("hex:" + "ab" * 16, environ={}) == b"\xab" * 16
    assert key_from_env_or_config(None, env_var="K", environ={"K": "k" * 20}) == b"k" * 20


@pytest.mark.parametrize("value", ["short", "hex:zz", "hex:abcd"])
def test_bad_keys_are_config_errors(value):
    with pytest.raises(ConfigError):
        key_from_env_or_config(value, environ={})
    with pytest.raises(ConfigError):
        Codec(b"short")
