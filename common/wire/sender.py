"""The sending side of the state packet: sequence numbers, session nonce, SAFE flag."""
from __future__ import annotations

from common.wire.packet import _ZERO2, _ZERO3, FLAG_SAFE_STATE, Codec, Side, StatePacket


class StateSender:
    """Encodes one side's state packets: sequence numbers, session nonce, SAFE flag."""

    __slots__ = ("side", "codec", "nonce", "seq")

    def __init__(self, side: Side, codec: Codec, nonce: int):
        self.side = Side(side)
        self.codec = codec
        self.nonce = nonce & 0xFFFFFFFF
        self.seq = 0

    def packet(self, j: int, sample_time_ns: int, x_hat, safe: bool, force=_ZERO3, wave=_ZERO2,
               energy_j: float = 0.0) -> StatePacket:
        pkt = StatePacket(self.side, self.seq, j, sample_time_ns, tuple(x_hat),
                          FLAG_SAFE_STATE if safe else 0, self.nonce, tuple(force), tuple(wave), float(energy_j))
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        return pkt

    def encode(self, j: int, sample_time_ns: int, x_hat, safe: bool, force=_ZERO3, wave=_ZERO2,
               energy_j: float = 0.0) -> bytes:
        """``codec.encode(self.packet(...))`` without the packet object (same bytes)."""
        seq = self.seq
        self.seq = (seq + 1) & 0xFFFFFFFF
        return self.codec.encode_fields(self.side, seq, self.nonce, j, sample_time_ns, tuple(x_hat),
                                        FLAG_SAFE_STATE if safe else 0, None, force, wave, energy_j)
