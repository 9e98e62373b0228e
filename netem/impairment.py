"""One direction's impairment: :class:`Impairment`, its TOML table and its tc-netem text.

The text is read as iproute2's ``tc qdisc ... netem`` reads it (``tc/q_netem.c``
and the number parsers of ``lib/utils.c``, ``lib/utils_math.c``, ``tc/tc_util.c``
as of iproute2 6.9+): keywords may be abbreviated to any prefix, resolved in tc's
order (``d`` is delay, ``s`` is seed, ``r`` is reorder); an option given twice
keeps the values of its last occurrence, field by field (tc overwrites the
fields it parses), except a second ``loss`` after a non-zero or model loss,
which tc refuses; integers are C ``strtol`` base 0 (``010`` is 8, ``0x10`` is
16); sizes (``limit``, ``slot ... bytes``) are tc's ``get_size`` (``1k`` is 1024,
``010`` is 10, fractions are truncated).  What tc accepts but this emulator
cannot do is refused with a message that says what tc would do:

* a time without a unit (``delay 100``): iproute2 up to 6.8 read it as
  microseconds, 6.9 and later as nanoseconds, so the same text means a 1000x
  different delay depending on the tc version;
* ``seed N`` (tc seeds the kernel's netem PRNG; here ``network.seed`` does);
* ``distribution uniform`` (tc refuses it too: there is no ``uniform.dist``;
  uniform jitter is what no ``distribution`` gives), ``distribution
  experimental`` or a custom ``.dist`` file (read from tc's library directory;
  only the three built-in tables exist here), ``slot distribution ...``;
* ``ecn``, ``rate N%`` (a share of the device speed), a negative or too large
  slot limit (the kernel refuses those);
* ``slot ... bytes N packets N`` (tc only reads ``packets`` before ``bytes``).

Our own keywords, which tc does not have, are whole words only:
``preserve_order``, ``correlated_jitter``, ``corrupt_mode payload|drop`` and
``frame_overhead BYTES`` (see :class:`Impairment`).
"""
from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from common.errors import ConfigError
from netem.distributions import BUILTIN as _BUILTIN_TABLES

Distribution = Literal["uniform", "normal", "pareto", "paretonormal"]
LossModel = Literal["random", "state", "gemodel"]
CorruptMode = Literal["drop", "payload"]

#: the headers the kernel counts in ``qdisc_pkt_len`` that a payload lacks:
#: Ethernet 14 + IPv4 20 + UDP 8 bytes
UDP_IPV4_ETHERNET_BYTES = 42

_PCT_FIELDS = (
    "delay_correlation_pct", "loss_pct", "loss_correlation_pct",
    "loss_p13_pct", "loss_p31_pct", "loss_p32_pct", "loss_p23_pct", "loss_p14_pct",
    "loss_ge_p_pct", "loss_ge_r_pct", "loss_ge_1_h_pct", "loss_ge_1_k_pct",
    "duplicate_pct", "duplicate_correlation_pct", "corrupt_pct", "corrupt_correlation_pct",
    "reorder_pct", "reorder_correlation_pct",
)
_INT_MAX = 2**31 - 1


# --------------------------------------------------------------------------- #
# Impairment (configuration of one direction)
# --------------------------------------------------------------------------- #
@dataclass
class Impairment:
    """One direction's impairment; the defaults are a perfect link.

    Field names carry their units.  Percentages are 0..100.  ``None`` in the
    optional loss parameters means "tc's default" (see ``netem.core``).
    Build from TOML with ``common.dataclass_io.from_dict(Impairment, table)``,
    from tc syntax with :meth:`from_netem`, or from either with
    :func:`impairment_from_toml`.

    Beyond netem (ours; off by default, so the defaults are the kernel's):

    * ``correlated_jitter``: the delay correlation really correlates successive
      delays at the configured width (see ``netem.core``); netem's own
      ``tabledist`` takes the correlated number modulo 2 jitter (or the table
      size), which leaves the delays independent.
    * ``corrupt_mode = "payload"``: a corrupted packet is delivered with one
      payload bit flipped.  ``"drop"`` (the default) is netem's effect on a UDP
      application: the kernel flips a bit of the frame after the checksums were
      computed, so the receiving kernel discards it.
    * ``preserve_order``: jitter never reorders packets.

    ``frame_overhead_bytes`` (default 42, the Ethernet + IPv4 + UDP headers) is
    added to the payload length wherever the kernel counts bytes (``rate``,
    ``slot ... bytes``): netem sees frames, the emulator sees payloads.  tc's
    own ``rate`` PACKETOVERHEAD (``packet_overhead_bytes``) comes on top.

    Parameters
    ----------
    delay_ms, jitter_ms : float
        Mean one-way delay and jitter (ms), >= 0 (``delay TIME JITTER``).
    delay_correlation_pct : float
        Delay correlation (%); without ``correlated_jitter`` it has no effect, as in netem.
    distribution : {'uniform', 'normal', 'pareto', 'paretonormal'}
        Jitter distribution; ``uniform`` is netem's default (no table).
    correlated_jitter : bool
        Ours: the delay correlation correlates successive delays (see above).
    loss_model : {'random', 'state', 'gemodel'}
        Which loss generator the ``loss_*`` fields configure.
    loss_pct, loss_correlation_pct : float
        ``loss random PCT [CORR]`` (%).
    loss_p13_pct, loss_p31_pct, loss_p32_pct, loss_p23_pct, loss_p14_pct : float or None
        ``loss state`` transition probabilities (%); ``loss_p31_pct`` None is 100 - p13.
    loss_ge_p_pct, loss_ge_r_pct, loss_ge_1_h_pct, loss_ge_1_k_pct : float or None
        ``loss gemodel p r 1-h 1-k`` (%): good->bad, bad->good (None is 100 - p), loss
        in the bad state, loss in the good state.
    duplicate_pct, duplicate_correlation_pct : float
        Duplication probability and its correlation (%).
    corrupt_pct, corrupt_correlation_pct : float
        Corruption probability and its correlation (%).
    corrupt_mode : {'drop', 'payload'}
        What a corrupted packet does (see above).
    reorder_pct, reorder_correlation_pct : float
        Probability of sending a packet immediately, and its correlation (%); needs a delay.
    reorder_gap : int
        tc's ``gap N`` (>= 1).
    rate_bps : float
        Link rate (bit/s); 0 is unlimited.
    frame_overhead_bytes : int
        Bytes added to each payload where the kernel counts bytes (default 42).
    packet_overhead_bytes, cell_size_bytes, cell_overhead_bytes : int
        tc's ``rate RATE PACKETOVERHEAD CELLSIZE CELLOVERHEAD`` (bytes).
    slot_min_delay_ms, slot_max_delay_ms : float or None
        ``slot MIN MAX`` (ms); MIN 0 is no slotting, MAX None is MIN.
    slot_packets, slot_bytes : int
        ``slot ... packets N bytes B``: what one slot sends at most; 0 is unlimited.
    limit_packets : int
        Queue limit (packets); 0 drops every packet, as netem does.
    preserve_order : bool
        Ours: jitter never reorders packets.

    Raises
    ------
    ConfigError
        Naming the field, for a value out of range, of the wrong type, or set for a
        loss model that is not selected.
    """

    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    delay_correlation_pct: float = 0.0
    distribution: Distribution = "uniform"
    correlated_jitter: bool = False  # ours, beyond netem
    loss_model: LossModel = "random"
    # loss random PCT [CORR]
    loss_pct: float = 0.0
    loss_correlation_pct: float = 0.0
    # loss state p13 [p31 [p32 [p23 [p14]]]]
    loss_p13_pct: float = 0.0
    loss_p31_pct: float | None = None  # default 100 - p13
    loss_p32_pct: float = 0.0
    loss_p23_pct: float = 100.0
    loss_p14_pct: float = 0.0
    # loss gemodel p [r [1-h [1-k]]]
    loss_ge_p_pct: float = 0.0
    loss_ge_r_pct: float | None = None  # default 100 - p
    loss_ge_1_h_pct: float = 100.0  # loss probability in the bad state
    loss_ge_1_k_pct: float = 0.0  # loss probability in the good state
    duplicate_pct: float = 0.0
    duplicate_correlation_pct: float = 0.0
    corrupt_pct: float = 0.0
    corrupt_correlation_pct: float = 0.0
    corrupt_mode: CorruptMode = "drop"
    reorder_pct: float = 0.0
    reorder_correlation_pct: float = 0.0
    reorder_gap: int = 1
    rate_bps: float = 0.0  # 0 = unlimited
    frame_overhead_bytes: int = UDP_IPV4_ETHERNET_BYTES
    packet_overhead_bytes: int = 0
    cell_size_bytes: int = 0
    cell_overhead_bytes: int = 0
    slot_min_delay_ms: float = 0.0  # 0 = no slotting
    slot_max_delay_ms: float | None = None  # default = min
    slot_packets: int = 0  # 0 = unlimited
    slot_bytes: int = 0  # 0 = unlimited
    limit_packets: int = 1000  # 0: every packet is dropped (as netem does)
    preserve_order: bool = False  # ours, beyond netem: jitter never reorders

    # ---- validation ------------------------------------------------------
    def __post_init__(self) -> None:
        def num(name: str) -> float:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ConfigError(name, f"must be a number, got {v!r}")
            if not math.isfinite(v):
                raise ConfigError(name, f"must be finite, got {v!r}")
            return float(v)

        def integer(name: str, lo: int | None = None, hi: int | None = None) -> int:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(name, f"must be an integer, got {v!r}")
            if lo is not None and v < lo:
                raise ConfigError(name, f"must be >= {lo}, got {v}")
            if hi is not None and v > hi:
                raise ConfigError(name, f"must be <= {hi}, got {v}")
            return v

        for name in ("delay_ms", "jitter_ms", "rate_bps", "slot_min_delay_ms"):
            if num(name) < 0:
                raise ConfigError(name, f"must be >= 0, got {getattr(self, name)!r}")
        for name in _PCT_FIELDS:
            if getattr(self, name) is None:
                continue
            v = num(name)
            if not 0.0 <= v <= 100.0:
                raise ConfigError(name, f"must be a percentage in [0, 100], got {v!r}")
        if self.slot_max_delay_ms is not None:
            if num("slot_max_delay_ms") < self.slot_min_delay_ms:
                raise ConfigError("slot_max_delay_ms", "must be >= slot_min_delay_ms")
        if self.distribution not in ("uniform", "normal", "pareto", "paretonormal"):
            raise ConfigError(
                "distribution",
                f"must be one of 'uniform', 'normal', 'pareto', 'paretonormal', got {self.distribution!r}",
            )
        if self.loss_model not in ("random", "state", "gemodel"):
            raise ConfigError("loss_model", f"must be one of 'random', 'state', 'gemodel', got {self.loss_model!r}")
        if self.corrupt_mode not in ("drop", "payload"):
            raise ConfigError("corrupt_mode", f"must be 'drop' or 'payload', got {self.corrupt_mode!r}")
        for name in ("preserve_order", "correlated_jitter"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(name, f"must be true or false, got {getattr(self, name)!r}")
        integer("reorder_gap", 1)
        integer("frame_overhead_bytes", 0)
        integer("packet_overhead_bytes", -_INT_MAX - 1, _INT_MAX)
        integer("cell_size_bytes", 0, 2**32 - 1)
        integer("cell_overhead_bytes", -_INT_MAX - 1, _INT_MAX)
        integer("slot_packets", 0, _INT_MAX)
        integer("slot_bytes", 0, _INT_MAX)
        integer("limit_packets", 0, 2**32 - 1)
        if self.cell_size_bytes and self.cell_size_bytes + self.cell_overhead_bytes <= 0:
            raise ConfigError("cell_overhead_bytes", "cell_size_bytes + cell_overhead_bytes must be > 0")
        if self.reorder_pct > 0 and self.delay_ms == 0:
            raise ConfigError("reorder_pct", "reordering needs a delay: set delay_ms > 0 (as tc-netem requires)")
        # parameters of a loss model that is not selected are a mistake, not a no-op
        defaults = _DEFAULTS
        groups = {
            "random": ("loss_pct", "loss_correlation_pct"),
            "state": ("loss_p13_pct", "loss_p31_pct", "loss_p32_pct", "loss_p23_pct", "loss_p14_pct"),
            "gemodel": ("loss_ge_p_pct", "loss_ge_r_pct", "loss_ge_1_h_pct", "loss_ge_1_k_pct"),
        }
        for model, names in groups.items():
            if model == self.loss_model:
                continue
            for name in names:
                if getattr(self, name) != defaults[name]:
                    raise ConfigError(name, f"only applies to loss_model = '{model}' (loss_model is '{self.loss_model}')")
        if self.loss_model == "state":
            if self.loss_p13_pct + self.loss_p14_pct > 100.0:
                raise ConfigError("loss_p14_pct", "loss_p13_pct + loss_p14_pct must be <= 100")
            if self.p31_pct + self.loss_p32_pct > 100.0:
                raise ConfigError("loss_p32_pct", "loss_p31_pct + loss_p32_pct must be <= 100")

    # ---- resolved defaults ----------------------------------------------
    @property
    def p31_pct(self) -> float:
        """p31 of ``loss state`` with tc's default filled in (%)."""
        return 100.0 - self.loss_p13_pct if self.loss_p31_pct is None else self.loss_p31_pct

    @property
    def ge_r_pct(self) -> float:
        """r of ``loss gemodel`` with tc's default filled in (%)."""
        return 100.0 - self.loss_ge_p_pct if self.loss_ge_r_pct is None else self.loss_ge_r_pct

    @property
    def slot_max_ms(self) -> float:
        """The slot's largest delay with its default (the smallest) filled in (ms)."""
        return self.slot_min_delay_ms if self.slot_max_delay_ms is None else self.slot_max_delay_ms

    def resolved(self) -> "Impairment":
        """Same impairment with every ``None`` default filled in (for comparisons).

        Returns
        -------
        Impairment
            A copy; None stays where the setting does not apply (another loss model,
            no slotting).
        """
        return dataclasses.replace(
            self,
            loss_p31_pct=self.p31_pct if self.loss_model == "state" else None,
            loss_ge_r_pct=self.ge_r_pct if self.loss_model == "gemodel" else None,
            slot_max_delay_ms=self.slot_max_ms if self.slot_min_delay_ms > 0 else None,
        )

    def loss_rate(self) -> float:
        """Stationary loss probability (0..1) of the configured loss model
        (exact for ``state``/``gemodel``/uncorrelated ``random``).

        Returns
        -------
        float
            The long-run fraction of packets lost, 0..1.
        """
        if self.loss_model == "random":
            return self.loss_pct / 100.0
        if self.loss_model == "gemodel":
            p, r = self.loss_ge_p_pct / 100.0, self.ge_r_pct / 100.0
            lb, lg = self.loss_ge_1_h_pct / 100.0, self.loss_ge_1_k_pct / 100.0
            if p + r == 0:
                return lg
            return (r * lg + p * lb) / (p + r)
        pi = _four_state_stationary(self)
        return float(pi[2] + pi[3])

    # ---- tc syntax ---------------------------------------------------------
    @classmethod
    def from_netem(cls, text: str, tc_quirks: bool = False) -> "Impairment":
        """Parse Linux ``tc qdisc ... netem`` option text (see the module docstring).

        ``tc_quirks=True``: the impairment the kernel ends up with, quirks of
        tc included.  There is one: tc sends the duplicate correlation only in
        the attribute it shares with the delay and loss correlations, and sends
        that attribute only when a delay, loss, reorder or corrupt correlation
        is given; so ``duplicate 5% 30%`` alone gives the kernel no duplicate
        correlation.  By default the correlation written is the one applied.

        Parameters
        ----------
        text : str
            tc-netem options, e.g. ``"delay 100ms 10ms loss 1%"``.
        tc_quirks : bool, optional
            Read the text as the kernel ends up seeing it (see above).

        Returns
        -------
        Impairment
            The impairment the text configures.

        Raises
        ------
        ConfigError
            For text tc refuses, or accepts but this emulator cannot do (the message
            says what tc would do).
        """
        return parse_netem(text, tc_quirks=tc_quirks)

    def to_netem(self) -> str:
        """tc-netem option text for this impairment (``from_netem`` round-trips it).

        Our extensions are emitted as trailing keywords (``preserve_order``,
        ``correlated_jitter``, ``corrupt_mode payload``, ``frame_overhead N``),
        which tc itself would not accept.  A duplicate correlation without any
        other correlation is written with an explicit ``0%`` delay correlation,
        so that tc sends it to the kernel too.

        Returns
        -------
        str
            The options, space-separated, always ending with ``limit N`` and then our
            extensions that are not at their defaults.
        """
        return format_netem(self)


_DEFAULTS = {f.name: f.default for f in dataclasses.fields(Impairment)}


def _four_state_stationary(imp: Impairment) -> np.ndarray:
    p13, p31, p32 = imp.loss_p13_pct / 100, imp.p31_pct / 100, imp.loss_p32_pct / 100
    p23, p14 = imp.loss_p23_pct / 100, imp.loss_p14_pct / 100
    P = np.array([
        [1 - p13 - p14, 0.0, p13, p14],
        [0.0, 1 - p23, p23, 0.0],
        [p31, p32, 1 - p31 - p32, 0.0],
        [1.0, 0.0, 0.0, 0.0],
    ])
    A = np.vstack([P.T - np.eye(4), np.ones(4)])
    b = np.zeros(5)
    b[-1] = 1.0
    pi, *_ = np.linalg.lstsq(A, b, rcond=None)
    return pi


def impairment_from_toml(value: "str | dict | Impairment") -> Impairment:
    """Impairment from a TOML value: a tc-netem string, or a table of fields,
    or a table ``{netem = "delay ...", <field> = ...}`` (text, then overrides).

    Parameters
    ----------
    value : str or dict or Impairment
        The TOML value; an Impairment is returned as is.

    Returns
    -------
    Impairment
        The impairment it describes.

    Raises
    ------
    ConfigError
        Naming the field, for bad text, an unknown key or a bad value.
    """
    from common.dataclass_io import from_dict

    if isinstance(value, Impairment):
        return value
    if isinstance(value, str):
        return Impairment.from_netem(value)
    if isinstance(value, dict):
        if "netem" in value:
            text = value["netem"]
            if not isinstance(text, str):
                raise ConfigError("netem", f"must be a string of tc-netem options, got {text!r}")
            base = Impairment.from_netem(text)
            rest = {k: v for k, v in value.items() if k != "netem"}
            if not rest:
                return base
            unknown = [k for k in rest if k not in _DEFAULTS]
            if unknown:
                raise ConfigError(unknown[0], f"unknown key (known: netem, {', '.join(sorted(_DEFAULTS))})")
            merged = {f.name: getattr(base, f.name) for f in dataclasses.fields(Impairment)}
            merged.update(rest)
            return from_dict(Impairment, merged)
        return from_dict(Impairment, value)
    raise ConfigError("netem", f"must be a tc-netem string or a table, got {type(value).__name__}")


# --------------------------------------------------------------------------- #
# tc's number parsers
# --------------------------------------------------------------------------- #
# strtod's decimal and hexadecimal forms (inf and nan are refused below)
_STRTOD_RE = re.compile(
    r"[+-]?(?:0[xX](?:[0-9a-fA-F]+\.?[0-9a-fA-F]*|\.[0-9a-fA-F]+)(?:[pP][+-]?\d+)?"
    r"|(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)"
)
_STRTOL_RE = re.compile(r"([+-]?)(0[xX][0-9a-fA-F]+|0[0-7]*|[1-9][0-9]*)")

_TIME_UNITS = {  # -> milliseconds (tc get_time64, case-insensitive)
    "s": 1e3, "sec": 1e3, "secs": 1e3,
    "ms": 1.0, "msec": 1.0, "msecs": 1.0,
    "us": 1e-3, "usec": 1e-3, "usecs": 1e-3,
    "ns": 1e-6, "nsec": 1e-6, "nsecs": 1e-6,
}
_RATE_UNITS = {  # -> bits per second (tc get_rate64, case-insensitive); no unit: bit/s
    "": 1, "bit": 1, "kibit": 1024, "kbit": 1000, "mibit": 1024**2, "mbit": 1000**2,
    "gibit": 1024**3, "gbit": 1000**3, "tibit": 1024**4, "tbit": 1000**4,
    "bps": 8, "kibps": 8 * 1024, "kbps": 8000, "mibps": 8 * 1024**2, "mbps": 8 * 1000**2,
    "gibps": 8 * 1024**3, "gbps": 8 * 1000**3, "tibps": 8 * 1024**4, "tbps": 8 * 1000**4,
}
_SIZE_UNITS = {  # -> bytes (tc get_size, case-insensitive); kbit etc. are bits / 8 in integers
    "": 1, "b": 1, "k": 1024, "kb": 1024, "m": 1024**2, "mb": 1024**2, "g": 1024**3, "gb": 1024**3,
    "kbit": 1024 // 8, "mbit": 1024 * 1024 // 8, "gbit": 1024 * 1024 * 1024 // 8,
}


def _strtod(tok: str) -> tuple[float, str] | None:
    """C strtod on a whole token: (value, rest) or None if it does not start with a number."""
    m = _STRTOD_RE.match(tok)
    if not m:
        return None
    s = m.group(0)
    body = s.lstrip("+-")
    if body[:2] in ("0x", "0X"):
        if "p" not in body and "P" not in body:
            body += "p0"
        v = float.fromhex(body)
        v = -v if s.startswith("-") else v
    else:
        v = float(s)
    return v, tok[m.end():]


def _number(tok: str, what: str, example: str) -> tuple[float, str]:
    got = _strtod(tok)
    if got is None:
        raise ConfigError("netem", f"'{what}': expected {example}, got {tok!r}")
    if not math.isfinite(got[0]):
        raise ConfigError("netem", f"'{what}': must be finite, got {tok!r}")
    return got


def _time_ms(tok: str, what: str) -> float:
    """tc get_time64, except that a unit is required."""
    v, unit = _number(tok, what, "a time like 300ms, 500us or 1s")
    if unit == "":
        raise ConfigError(
            "netem",
            f"'{what}': {tok!r} has no unit; iproute2 up to 6.8 reads a bare time as microseconds, "
            f"6.9 and later as nanoseconds, so write {tok}us, {tok}ns (or {tok}ms)",
        )
    if unit.lower() not in _TIME_UNITS:
        raise ConfigError("netem", f"'{what}': unknown time unit {unit!r} in {tok!r} (use s, ms, us, ns)")
    if v < 0:
        raise ConfigError("netem", f"'{what}': time must be >= 0, got {tok!r}")
    return v * _TIME_UNITS[unit.lower()]


def _pct(tok: str, what: str) -> float:
    """tc parse_percent: a number in [0, 100], '%' optional."""
    v, unit = _number(tok, what, "a percentage like 5%")
    if unit not in ("", "%"):
        raise ConfigError("netem", f"'{what}': expected a percentage like 5%, got {tok!r}")
    if not 0.0 <= v <= 100.0:
        raise ConfigError("netem", f"'{what}': percentage must be in [0, 100], got {tok!r}")
    return v


def _rate_bps(tok: str, what: str) -> float:
    """tc get_rate64 (no unit: bits per second)."""
    if "%" in tok:
        raise ConfigError("netem", f"'{what}': tc reads {tok!r} as a share of the device's link speed; "
                                   "there is no device here, give a rate like 2mbit")
    v, unit = _number(tok, what, "a rate like 2mbit, 500kbit or 1MBps")
    if unit.lower() not in _RATE_UNITS:
        raise ConfigError("netem", f"'{what}': unknown rate unit {unit!r} in {tok!r} "
                                   "(use bit, kbit, mbit, gbit, bps, kbps, ...)")
    if v < 0:
        raise ConfigError("netem", f"'{what}': rate must be >= 0, got {tok!r}")
    return v * _RATE_UNITS[unit.lower()]


def _size(tok: str, what: str, hi: int = 2**32 - 1) -> int:
    """tc get_size: a size with an optional unit, truncated to an integer."""
    v, unit = _number(tok, what, "a size like 1500 or 64kb")
    if unit.lower() not in _SIZE_UNITS or v < 0:
        raise ConfigError("netem", f"'{what}': expected a size like 1500, 1k or 64kb, got {tok!r}")
    n = int(v * _SIZE_UNITS[unit.lower()])
    if n > hi:
        raise ConfigError("netem", f"'{what}': must be <= {hi}, got {tok!r}")
    return n


def _c_int(tok: str) -> int | None:
    """C strtol/strtoul with base 0 on a whole token (None if it is not one)."""
    m = _STRTOL_RE.fullmatch(tok)
    if not m:
        return None
    sign, body = m.groups()
    if body[:2] in ("0x", "0X"):
        v = int(body[2:], 16)
    elif len(body) > 1 and body[0] == "0":
        v = int(body, 8)
    else:
        v = int(body)
    return -v if sign == "-" else v


def _u32(tok: str, what: str) -> int:
    """tc get_u32(..., 0)."""
    v = _c_int(tok)
    if v is None:
        raise ConfigError("netem", f"'{what}': expected an integer, got {tok!r}")
    if not 0 <= v <= 2**32 - 1:
        raise ConfigError("netem", f"'{what}': must be an integer in [0, 4294967295], got {tok!r}")
    return v


def _s32(tok: str, what: str) -> int:
    """tc get_s32(..., 0)."""
    v = _c_int(tok)
    if v is None:
        raise ConfigError("netem", f"'{what}': expected an integer, got {tok!r}")
    if not -_INT_MAX - 1 <= v <= _INT_MAX:
        raise ConfigError("netem", f"'{what}': must be a 32-bit integer, got {tok!r}")
    return v


# --------------------------------------------------------------------------- #
# tc-netem text
# --------------------------------------------------------------------------- #
# tc's keywords in the order q_netem.c tries them: an abbreviation is the first match
_TC_KEYWORDS = ("limit", "latency", "delay", "loss", "drop", "seed", "ecn", "reorder", "corrupt", "gap",
                "duplicate", "distribution", "rate", "slot")
_OUR_KEYWORDS = ("preserve_order", "correlated_jitter", "corrupt_mode", "frame_overhead")


def _keyword(tok: str) -> str | None:
    """tc's ``matches()``: a keyword may be abbreviated to any non-empty prefix;
    our own keywords must be written in full."""
    if tok in _OUR_KEYWORDS:
        return tok
    if not tok:
        return None
    for kw in _TC_KEYWORDS:
        if kw.startswith(tok):
            return {"latency": "delay", "drop": "loss"}.get(kw, kw)
    return None


def _prefix_of(tok: str, word: str) -> bool:
    return bool(tok) and word.startswith(tok)


class _Tokens:
    def __init__(self, text: str):
        self.toks = text.split()
        self.i = 0

    def more(self) -> bool:
        return self.i < len(self.toks)

    def peek(self) -> str | None:
        return self.toks[self.i] if self.more() else None

    def next_is_number(self) -> bool:  # tc NEXT_IS_NUMBER: next token starts with a digit
        return self.more() and self.toks[self.i][:1].isdigit()

    def next_is_signed_number(self) -> bool:  # tc NEXT_IS_SIGNED_NUMBER
        return self.more() and (self.toks[self.i][:1].isdigit() or self.toks[self.i][:1] == "-")

    def take(self, what: str) -> str:
        if not self.more():
            raise ConfigError("netem", f"'{what}' needs a value, got end of text")
        tok = self.toks[self.i]
        self.i += 1
        return tok


_KNOWN = ("limit, delay, distribution, loss, duplicate, corrupt, reorder, gap, rate, slot "
          "(and ours: preserve_order, correlated_jitter, corrupt_mode, frame_overhead)")


def parse_netem(text: str, tc_quirks: bool = False) -> Impairment:
    """Parse tc-netem option text into an :class:`Impairment` (see the module docstring;
    ``tc_quirks``: see :meth:`Impairment.from_netem`).

    Parameters
    ----------
    text : str
        tc-netem options.
    tc_quirks : bool, optional
        Drop a duplicate correlation that tc would not send to the kernel.

    Returns
    -------
    Impairment
        The impairment the text configures.

    Raises
    ------
    ConfigError
        Field ``netem``, with a message naming the option at fault.
    """
    if not isinstance(text, str):
        raise ConfigError("netem", f"must be a string of tc-netem options, got {type(text).__name__}")
    t = _Tokens(text)
    kw: dict[str, Any] = {}
    dist_given = False
    corr_sent = False  # tc's present[TCA_NETEM_CORR]
    loss_nonzero_or_model = False  # tc: opt.loss > 0 || loss_type != NETEM_LOSS_UNSPEC
    gap: int | None = None
    while t.more():
        raw = t.take("option")
        key = _keyword(raw)
        if key is None:
            if _prefix_of(raw, "packets") or _prefix_of(raw, "bytes"):
                raise ConfigError("netem", f"{raw!r} out of place: tc reads 'slot MIN [MAX] [packets N] "
                                           "[bytes N]', packets before bytes")
            raise ConfigError("netem", f"unknown option {raw!r} (expected one of: {_KNOWN})")
        if key == "limit":
            kw["limit_packets"] = _size(t.take("limit"), "limit")
        elif key == "delay":
            kw["delay_ms"] = _time_ms(t.take("delay"), "delay")
            if t.next_is_number():
                kw["jitter_ms"] = _time_ms(t.take("delay jitter"), "delay jitter")
                if t.next_is_number():
                    kw["delay_correlation_pct"] = _pct(t.take("delay correlation"), "delay correlation")
                    corr_sent = True
        elif key == "loss":
            if loss_nonzero_or_model:
                raise ConfigError("netem", "'loss' given twice (tc: \"duplicate loss argument\"; "
                                           "tc only accepts a second loss after 'loss 0%')")
            model = t.take("loss")
            if model[:1].isdigit():  # the old syntax: loss PCT = loss random PCT
                model, t.i = "random", t.i - 1
            if model == "random":
                kw["loss_model"] = "random"
                kw["loss_pct"] = _pct(t.take("loss random"), "loss random")
                loss_nonzero_or_model = kw["loss_pct"] > 0
                if t.next_is_number():
                    kw["loss_correlation_pct"] = _pct(t.take("loss correlation"), "loss correlation")
                    corr_sent = True
            elif model in ("state", "gemodel"):
                loss_nonzero_or_model = True
                kw["loss_model"] = model
                if model == "state":
                    names = ("loss_p13_pct", "loss_p31_pct", "loss_p32_pct", "loss_p23_pct", "loss_p14_pct")
                    labels = ("p13", "p31", "p32", "p23", "p14")
                else:
                    names = ("loss_ge_p_pct", "loss_ge_r_pct", "loss_ge_1_h_pct", "loss_ge_1_k_pct")
                    labels = ("p", "r", "1-h", "1-k")
                kw[names[0]] = _pct(t.take(f"loss {model} {labels[0]}"), f"loss {model} {labels[0]}")
                for name, label in zip(names[1:], labels[1:]):
                    if not t.next_is_number():
                        break
                    kw[name] = _pct(t.take(f"loss {model} {label}"), f"loss {model} {label}")
            else:
                raise ConfigError("netem", f"'loss': unknown loss model {model!r} (random, state, gemodel)")
        elif key == "seed":
            raise ConfigError("netem", "'seed': tc (iproute2 6.6+) seeds the kernel's netem PRNG with it; "
                                       "this emulator's draws are seeded by network.seed (one stream per "
                                       "direction): set that instead")
        elif key == "ecn":
            raise ConfigError("netem", "'ecn': tc makes netem mark ECN-capable packets CE instead of dropping "
                                       "them; there is no IP header here to mark, so 'ecn' is not supported")
        elif key in ("reorder", "corrupt", "duplicate"):
            kw[f"{key}_pct"] = _pct(t.take(key), key)
            if t.next_is_number():
                kw[f"{key}_correlation_pct"] = _pct(t.take(f"{key} correlation"), f"{key} correlation")
                if key != "duplicate":  # tc's duplicate branch does not mark the correlation present
                    corr_sent = True
        elif key == "gap":
            gap = _u32(t.take("gap"), "gap")
        elif key == "distribution":
            name = t.take("distribution")
            if name == "uniform":
                raise ConfigError("netem", "'distribution uniform': tc refuses it (there is no uniform.dist); "
                                           "uniform jitter is netem's default: leave 'distribution' out")
            if name not in _BUILTIN_TABLES:
                raise ConfigError("netem", f"'distribution {name}': tc reads the table from {name}.dist in its "
                                           "library directory (TC_LIB_DIR, or /usr/lib/tc); this emulator has "
                                           "only the built-in normal, pareto and paretonormal tables")
            kw["distribution"] = name
            dist_given = True
        elif key == "rate":
            kw["rate_bps"] = _rate_bps(t.take("rate"), "rate")
            if t.next_is_signed_number():
                kw["packet_overhead_bytes"] = _s32(t.take("rate packetoverhead"), "rate packetoverhead")
            if t.next_is_number():
                kw["cell_size_bytes"] = _u32(t.take("rate cellsize"), "rate cellsize")
            if t.next_is_signed_number():
                kw["cell_overhead_bytes"] = _s32(t.take("rate celloverhead"), "rate celloverhead")
        elif key == "slot":
            if not t.next_is_number():
                nxt = t.peek() or "end of text"
                if nxt == "distribution":
                    raise ConfigError("netem", "'slot distribution' is not supported (slot MIN_DELAY [MAX_DELAY] is)")
                raise ConfigError("netem", f"'slot': expected MIN_DELAY [MAX_DELAY], got {nxt!r}")
            kw["slot_min_delay_ms"] = _time_ms(t.take("slot min_delay"), "slot min_delay")
            kw["slot_max_delay_ms"] = None  # tc: max = min unless given
            if t.next_is_number():
                kw["slot_max_delay_ms"] = _time_ms(t.take("slot max_delay"), "slot max_delay")
                if kw["slot_max_delay_ms"] < kw["slot_min_delay_ms"]:
                    raise ConfigError("netem", "'slot max_delay': must be >= min_delay")
            if t.more() and _prefix_of(t.peek(), "packets"):
                t.take("slot")
                n = _s32(t.take("slot packets"), "slot packets")
                if n < 0:
                    raise ConfigError("netem", "'slot packets': tc passes a negative count on and the kernel "
                                               "refuses it (\"negative slot limit\")")
                kw["slot_packets"] = n
            if t.more() and _prefix_of(t.peek(), "bytes"):
                t.take("slot")
                n = _size(t.take("slot bytes"), "slot bytes")
                if n > _INT_MAX:
                    raise ConfigError("netem", "'slot bytes': tc casts it to a signed int, and the kernel "
                                               "refuses the negative result (\"negative slot limit\")")
                kw["slot_bytes"] = n
        elif key == "preserve_order":
            kw["preserve_order"] = True
        elif key == "correlated_jitter":
            kw["correlated_jitter"] = True
        elif key == "corrupt_mode":
            mode = t.take("corrupt_mode")
            if mode not in ("drop", "payload"):
                raise ConfigError("netem", f"'corrupt_mode': expected drop or payload, got {mode!r}")
            kw["corrupt_mode"] = mode
        elif key == "frame_overhead":
            tok = t.take("frame_overhead")
            n = _c_int(tok)
            if n is None or n < 0:
                raise ConfigError("netem", f"'frame_overhead': expected a byte count >= 0, got {tok!r}")
            kw["frame_overhead_bytes"] = n
    # tc's cross-checks
    if kw.get("reorder_pct", 0.0) > 0:
        if kw.get("delay_ms", 0.0) == 0:
            raise ConfigError("netem", "'reorder': reordering not possible without specifying some delay")
        kw["reorder_gap"] = gap if gap else 1
    elif gap:
        raise ConfigError("netem", "'gap': gap specified without reorder probability")
    if dist_given and (kw.get("delay_ms", 0.0) == 0 or kw.get("jitter_ms", 0.0) == 0):
        raise ConfigError("netem", "'distribution': distribution specified but no latency and jitter values")
    if kw.get("loss_model", "random") != "random":
        # 'loss 0% [C] loss gemodel ...': the random-loss fields have no effect in the kernel
        kw.pop("loss_pct", None)
        kw.pop("loss_correlation_pct", None)
    if tc_quirks and not corr_sent:
        kw.pop("duplicate_correlation_pct", None)
    try:
        return Impairment(**kw)
    except ConfigError as exc:
        raise ConfigError("netem", f"{exc.field}: {exc.reason}") from None


def _fmt(x: float) -> str:
    """Shortest exact text for a float (repr), without a useless '.0'."""
    s = repr(float(x))
    if s.endswith(".0"):
        s = s[:-2]
    return s


def _fmt_rate(bps: float) -> str:
    for unit, scale in (("gbit", 1e9), ("mbit", 1e6), ("kbit", 1e3)):
        v = bps / scale
        if v >= 1 and v == int(v) and int(v) * scale == bps:
            return f"{int(v)}{unit}"
    return f"{_fmt(bps)}bit"


def format_netem(imp: Impairment) -> str:
    """tc-netem text for ``imp`` (see :meth:`Impairment.to_netem`).

    Parameters
    ----------
    imp : Impairment
        The impairment to write.

    Returns
    -------
    str
        The option text; :func:`parse_netem` reads it back to ``imp``.
    """
    out: list[str] = []
    other_corr = (imp.delay_correlation_pct or imp.reorder_correlation_pct or imp.corrupt_correlation_pct
                  or (imp.loss_model == "random" and imp.loss_correlation_pct))
    dup_corr_marker = bool(imp.duplicate_correlation_pct and imp.duplicate_pct and not other_corr)
    if imp.delay_ms or imp.jitter_ms or imp.delay_correlation_pct or dup_corr_marker:
        out += ["delay", f"{_fmt(imp.delay_ms)}ms"]
        if imp.jitter_ms or imp.delay_correlation_pct or dup_corr_marker:
            out.append(f"{_fmt(imp.jitter_ms)}ms")
            if imp.delay_correlation_pct or dup_corr_marker:
                out.append(f"{_fmt(imp.delay_correlation_pct)}%")
    if imp.distribution != "uniform":
        out += ["distribution", imp.distribution]
    if imp.loss_model == "random":
        if imp.loss_pct or imp.loss_correlation_pct:
            out += ["loss", "random", f"{_fmt(imp.loss_pct)}%"]
            if imp.loss_correlation_pct:
                out.append(f"{_fmt(imp.loss_correlation_pct)}%")
    elif imp.loss_model == "state":
        vals = [imp.loss_p13_pct, imp.loss_p31_pct, imp.loss_p32_pct, imp.loss_p23_pct, imp.loss_p14_pct]
        dflt = [None, None, 0.0, 100.0, 0.0]
        n = len(vals)
        while n > 1 and vals[n - 1] == dflt[n - 1]:
            n -= 1
        vals[1] = imp.p31_pct if vals[1] is None else vals[1]
        out += ["loss", "state"] + [f"{_fmt(v)}%" for v in vals[:n]]
    else:
        vals = [imp.loss_ge_p_pct, imp.loss_ge_r_pct, imp.loss_ge_1_h_pct, imp.loss_ge_1_k_pct]
        dflt = [None, None, 100.0, 0.0]
        n = len(vals)
        while n > 1 and vals[n - 1] == dflt[n - 1]:
            n -= 1
        vals[1] = imp.ge_r_pct if vals[1] is None else vals[1]
        out += ["loss", "gemodel"] + [f"{_fmt(v)}%" for v in vals[:n]]
    for key in ("duplicate", "corrupt", "reorder"):
        p, c = getattr(imp, f"{key}_pct"), getattr(imp, f"{key}_correlation_pct")
        if p or c:
            out += [key, f"{_fmt(p)}%"]
            if c:
                out.append(f"{_fmt(c)}%")
    if imp.reorder_gap != 1 and imp.reorder_pct:
        out += ["gap", str(imp.reorder_gap)]
    if imp.rate_bps:
        out += ["rate", _fmt_rate(imp.rate_bps)]
        if imp.packet_overhead_bytes or imp.cell_size_bytes or imp.cell_overhead_bytes:
            out.append(str(imp.packet_overhead_bytes))
            if imp.cell_size_bytes or imp.cell_overhead_bytes:
                out.append(str(imp.cell_size_bytes))
                if imp.cell_overhead_bytes:
                    out.append(str(imp.cell_overhead_bytes))
    if imp.slot_min_delay_ms or imp.slot_max_delay_ms:
        out += ["slot", f"{_fmt(imp.slot_min_delay_ms)}ms"]
        if imp.slot_max_delay_ms is not None:
            out.append(f"{_fmt(imp.slot_max_delay_ms)}ms")
        if imp.slot_packets:
            out += ["packets", str(imp.slot_packets)]
        if imp.slot_bytes:
            out += ["bytes", str(imp.slot_bytes)]
    out += ["limit", str(imp.limit_packets)]
    if imp.preserve_order:
        out.append("preserve_order")
    if imp.correlated_jitter:
        out.append("correlated_jitter")
    if imp.corrupt_mode != "drop":
        out += ["corrupt_mode", imp.corrupt_mode]
    if imp.frame_overhead_bytes != UDP_IPV4_ETHERNET_BYTES:
        out += ["frame_overhead", str(imp.frame_overhead_bytes)]
    return " ".join(out)
