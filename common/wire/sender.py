"""The sending side of the state packet: sequence numbers, session nonce, SAFE flag.

A sender's session is its nonce: random per process start, and a new one at each run-level
reset (``new_session``), with the sequence numbers from 0 again, as after a restart: the
peer's link tells the packets sent before the reset by their nonce (``common.wire.link``)."""
from __future__ import annotations

from common.wire.packet import _ZERO2, _ZERO3, _ZERO5, FLAG_SAFE_STATE, Codec, Side, StatePacket


class StateSender:
    """Encodes one side's state packets: sequence numbers, session nonce, SAFE flag.

    Parameters
    ----------
    side : Side
        The side that sends.
    codec : Codec
        Encodes the packets (with its key, if any).
    nonce : int
        The session nonce (u32; the low 32 bits are kept), random per process start.
    """

    __slots__ = ("side", "codec", "nonce", "seq")

    def __init__(self, side: Side, codec: Codec, nonce: int):
        self.side = Side(side)
        self.codec = codec
        self.nonce = nonce & 0xFFFFFFFF
        self.seq = 0

    def new_session(self, nonce: int) -> None:
        """Start a new session (a run-level reset): a new nonce, sequence numbers from 0.

        Parameters
        ----------
        nonce : int
            The new nonce (u32): not 0 and not the current one.

        Raises
        ------
        ValueError
            ``nonce`` is 0 or the current one.
        """
        nonce &= 0xFFFFFFFF
        if nonce == 0 or nonce == self.nonce:
            raise ValueError(f"a new session needs a new non-zero nonce, got {nonce}")
        self.nonce = nonce
        self.seq = 0

    def packet(self, j: int, sample_time_ns: int, x_hat, safe: bool, force=_ZERO3, wave=_ZERO2,
               energy_j: float = 0.0, model=_ZERO5) -> StatePacket:
        """The next packet of the stream (its sequence number is used up).

        Parameters
        ----------
        j : int
            The sample's control step (u64).
        sample_time_ns : int
            Its time, ns on the shared clock.
        x_hat : sequence of 6 float
            The sender's state estimate (chi, chi_dot): m, m, rad, m/s, m/s, rad/s.
        safe : bool
            The sender is in its safe state (``FLAG_SAFE_STATE``).
        force : sequence of 3 float
            Its interaction force, N, N, N m.
        wave : sequence of 2 float
            The wave variable it transmits.
        energy_j : float
            Its cumulative energy input at its port, J.
        model : sequence of 5 float
            The slave's surface model (``StatePacket.model``); zeros without one.

        Returns
        -------
        StatePacket
            The packet, with this sender's side, sequence number and nonce.
        """
        pkt = StatePacket(self.side, self.seq, j, sample_time_ns, tuple(x_hat),
                          FLAG_SAFE_STATE if safe else 0, self.nonce, tuple(force), tuple(wave), float(energy_j),
                          tuple(model))
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        return pkt

    def encode(self, j: int, sample_time_ns: int, x_hat, safe: bool, force=_ZERO3, wave=_ZERO2,
               energy_j: float = 0.0, model=_ZERO5) -> bytes:
        """``codec.encode(self.packet(...))`` without the packet object.

        Parameters
        ----------
        j, sample_time_ns, x_hat, safe, force, wave, energy_j, model
            As ``packet``.

        Returns
        -------
        bytes
            The same bytes, 172 (188 with the codec's key).
        """
        seq = self.seq
        self.seq = (seq + 1) & 0xFFFFFFFF
        return self.codec.encode_fields(self.side, seq, j, sample_time_ns, tuple(x_hat),
                                        FLAG_SAFE_STATE if safe else 0, self.nonce, force, wave, energy_j, model)
