"""Authenticated commands: ``netem/config``, ``control`` and ``master/operator``.

A command's payload (JSON) travels unchanged; its tag rides in the Zenoh sample's attachment,
so a subscriber that only reads commands (the dashboard's fake peers, a recorder) needs no
change. With the state packets' shared key (``common.runtime.auth.resolve_key``):

======  ====  =======  ==========================================================
offset  size  type     attachment field
======  ====  =======  ==========================================================
0       4     bytes    magic ``b"BLC1"``: a command tag, version 1
4       8     bytes    sender id: random per signer (process start)
12      8     u64      counter: strictly increasing per sender; the sender's wall
                       clock in ns (``max(last + 1, time_ns())``), so a receiver
                       that starts later can still refuse old captures
20      32    bytes    HMAC-SHA256(key, DOMAIN + key expression + 0x00 + bytes
                       0..19 + payload)
======  ====  =======  ==========================================================

The key expression is in the MAC: a command for ``netem/config`` is not a valid ``control``,
nor one of session ``a`` a valid one of session ``b``. ``DOMAIN`` keeps a command's MAC input
apart from a state packet's (which starts with the packet's magic ``BLT1``).

A receiver (``CommandVerifier``) drops, counts by reason (``COMMAND_REASONS``) and never applies:
- ``missing_tag``: it has a key and the command has no attachment;
- ``unexpected_tag``: it has no key and the command is tagged (a keyed sender: mismatched setup);
- ``bad_tag``: an attachment of the wrong size or magic, or a MAC that does not verify;
- ``replayed``: a valid tag whose counter is not above the last one accepted from that sender
  on that key expression, or older than ``MAX_AGE_S`` by the receiver's wall clock (a capture
  replayed to a receiver started after it: it cannot know the sender's last counter).
Without a key (``--insecure``, or loopback with no key) commands go untagged and are accepted,
as the state packets are.
"""
from __future__ import annotations

import hmac
import secrets
import struct
import threading
import time

from common.wire.packet import Codec

MAGIC = b"BLC1"
DOMAIN = b"bilateral command v1\x00"
_HEAD = struct.Struct("<4s8sQ")
MAC_SIZE = 32
ATTACHMENT_SIZE = _HEAD.size + MAC_SIZE   # 52
# a tagged command older than this (by the receiver's wall clock) is refused as replayed: the
# receiver may have started after the capture. Generous against clock skew between hosts
# (NTP keeps them within milliseconds); a receiver whose clock is further off than this from
# the sender's refuses that sender's commands, and says so in last_error.
MAX_AGE_S = 300.0
COMMAND_REASONS = ("missing_tag", "unexpected_tag", "bad_tag", "replayed")


def _mac(key: bytes, key_expr: str, head: bytes, payload: bytes) -> bytes:
    return hmac.digest(key, DOMAIN + key_expr.encode() + b"\x00" + head + payload, "sha256")


class CommandSigner:
    """Tags the commands of one sender (one per process).

    Parameters
    ----------
    key : bytes or None
        The shared key; None: commands go untagged (``attachment`` returns None).
    sender_id : bytes or None
        8 bytes naming this sender; default random.
    clock_ns : callable
        Wall clock in ns (the counter's base).
    """

    def __init__(self, key: bytes | None, sender_id: bytes | None = None, clock_ns=time.time_ns):
        self.key = Codec(key).key   # the packets' key checks
        self.sender_id = sender_id if sender_id is not None else secrets.token_bytes(8)
        if len(self.sender_id) != 8:
            raise ValueError("sender_id must be 8 bytes")
        self.clock_ns = clock_ns
        self._last = 0
        self._lock = threading.Lock()

    def attachment(self, key_expr: str, payload: bytes) -> bytes | None:
        """The attachment that tags ``payload`` for ``key_expr`` (None without a key)."""
        if self.key is None:
            return None
        with self._lock:
            counter = self._last = max(self._last + 1, int(self.clock_ns()))
        head = _HEAD.pack(MAGIC, self.sender_id, counter)
        return head + _mac(self.key, key_expr, head, bytes(payload))

    def put(self, session, key_expr: str, payload: bytes) -> None:
        """``session.put`` of a tagged (or, without a key, untagged) command."""
        att = self.attachment(key_expr, payload)
        if att is None:
            session.put(key_expr, payload)
        else:
            session.put(key_expr, payload, attachment=att)


_default: CommandSigner | None = None
_default_lock = threading.Lock()


def default_signer() -> CommandSigner:
    """The process's signer, keyed from ``$BILATERAL_KEY`` (how ``bilateral demo`` hands its key
    to its children) at first use, unless ``set_default_key`` named one before."""
    global _default
    with _default_lock:
        if _default is None:
            from common.runtime.auth import KEY_ENV
            from common.wire.packet import key_from_env_or_config
            _default = CommandSigner(key_from_env_or_config(None, KEY_ENV))
        return _default


def set_default_key(key: bytes | None) -> CommandSigner:
    """Make ``key`` the process's command key (e.g. from ``resolve_key`` of ``--key-file``)."""
    global _default
    with _default_lock:
        _default = CommandSigner(key)
        return _default


def put_command(session, key_expr: str, payload: bytes, signer: CommandSigner | None = None) -> None:
    """Publish one command on ``key_expr``, tagged by ``signer`` (default: ``default_signer()``).
    Every sender of commands goes through here."""
    (signer or default_signer()).put(session, key_expr, payload)


def attachment_of(sample) -> bytes | None:
    """A Zenoh sample's attachment as bytes, or None."""
    att = sample.attachment
    return None if att is None else att.to_bytes()


class CommandVerifier:
    """Checks commands' tags and refuses replays (module docstring); thread-safe.

    ``dropped`` counts refusals by reason; ``last_error`` says the last one in words.
    """

    def __init__(self, key: bytes | None, clock_ns=time.time_ns, max_age_s: float = MAX_AGE_S,
                 max_senders: int = 256):
        self.key = Codec(key).key   # the packets' key checks
        self.clock_ns = clock_ns
        self.max_age_ns = int(max_age_s * 1e9)
        self.max_senders = max_senders
        self.dropped = {r: 0 for r in COMMAND_REASONS}
        self.accepted = 0
        self.last_error: str | None = None
        # (sender id, key expression) -> last accepted counter: each key's stream is ordered on
        # its own (zenoh orders samples per key, not necessarily across keys)
        self._last: dict[tuple[bytes, str], int] = {}
        self._lock = threading.Lock()

    def _drop(self, reason: str, why: str) -> str:
        self.dropped[reason] += 1
        self.last_error = f"{reason}: {why}"
        return reason

    def check(self, key_expr: str, payload: bytes, attachment: bytes | None) -> str | None:
        """None if the command may be applied; else the reason it was dropped (counted)."""
        with self._lock:
            key = self.key
            if key is None:
                if attachment is not None:
                    return self._drop("unexpected_tag", f"{key_expr}: a tagged command, and this process has no key")
                self.accepted += 1
                return None
            if attachment is None:
                return self._drop("missing_tag", f"{key_expr}: an untagged command (the sender has no key)")
            att = bytes(attachment)
            if len(att) != ATTACHMENT_SIZE or att[:4] != MAGIC:
                return self._drop("bad_tag", f"{key_expr}: not a command tag ({len(att)} bytes)")
            head, mac = att[:_HEAD.size], att[_HEAD.size:]
            if not hmac.compare_digest(mac, _mac(key, key_expr, head, bytes(payload))):
                return self._drop("bad_tag", f"{key_expr}: the tag does not verify (another key?)")
            _, sender, counter = _HEAD.unpack(head)
            now = int(self.clock_ns())
            if counter < now - self.max_age_ns:
                return self._drop("replayed", f"{key_expr}: {(now - counter) / 1e9:.0f} s old by this "
                                              f"host's clock (a replay, or clocks that far apart)")
            stream = (sender, key_expr)
            last = self._last.get(stream)
            if last is not None and counter <= last:
                return self._drop("replayed", f"{key_expr}: counter {counter} not above {last}")
            if last is None and len(self._last) >= self.max_senders:
                # senders quiet for longer than max_age are refused by age anyway: forget them
                self._last = {s: c for s, c in self._last.items() if c >= now - self.max_age_ns}
            self._last[stream] = counter
            self.accepted += 1
            return None

    def stats(self) -> dict:
        with self._lock:
            return {"accepted": self.accepted, "dropped": dict(self.dropped), "last_error": self.last_error}
