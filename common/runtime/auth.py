"""The state packets' shared key: where a process gets it, and when it may run without one.

- ``resolve_key(realtime)``: ``realtime.key_file`` (``--key-file``), else ``realtime.key``
  (from a scenario file: never on a command line), else the environment variable
  ``BILATERAL_KEY`` (how ``bilateral demo`` hands its fresh key to its children), else the
  user's default key file, ``$XDG_CONFIG_HOME/bilateral/key`` or ``~/.config/bilateral/key``
  (``default_key_path``; ``realtime.default_key = false`` or ``--insecure`` skips it). Every
  key is checked: at least 16 bytes, at least ``MIN_DISTINCT_BYTES`` distinct byte values and
  ``MIN_KEY_BITS`` bits by its byte counts (``check_key``: catches a repeated letter or a
  short word repeated, not a guessable phrase).
- ``write_key_file(path)`` (``bilateral keygen [FILE]``, by default the default key file): 32
  random bytes as ``hex:...``, created with mode 0600 (its directory 0700); ``read_key_file``
  refuses a file that group or others may read or write, and says which.
- ``refuse_key_overrides``: ``--set realtime.key=...`` is refused (a command line is readable
  by every user of the host in ``/proc/PID/cmdline``); ``pin_key_file`` makes a relative
  ``realtime.key_file`` absolute once, in the process the user started.
- ``require_key``: master, slave and netem refuse to start without a key unless
  ``--insecure``, on loopback too; ``key_policy`` is the one line they print then.
"""
from __future__ import annotations

import argparse
import dataclasses
import ipaddress
import math
import os
import secrets
import stat
from collections import Counter
from pathlib import Path

from common.errors import ConfigError, UserError
from common.wire.packet import key_from_env_or_config

KEY_ENV = "BILATERAL_KEY"
MIN_DISTINCT_BYTES = 8
MIN_KEY_BITS = 48.0


def default_key_path(environ=None) -> Path:
    """The user's default key file: ``$XDG_CONFIG_HOME/bilateral/key`` (an absolute
    ``XDG_CONFIG_HOME`` only, as the XDG spec says), else ``~/.config/bilateral/key``."""
    env = os.environ if environ is None else environ
    base = env.get("XDG_CONFIG_HOME") or ""
    if not os.path.isabs(base):
        home = env.get("HOME") or os.path.expanduser("~")
        base = os.path.join(home, ".config")
    return Path(base) / "bilateral" / "key"


def generate_key() -> str:
    """A fresh key as text: ``hex:`` and 64 hex digits (32 random bytes)."""
    return "hex:" + secrets.token_hex(32)


def key_bits(key: bytes) -> float:
    """The key's length times the Shannon entropy of its byte counts, bits: an estimate from
    above of a key's strength (0 for one repeated byte; 128 for 32 bytes of 16 values twice)."""
    n = len(key)
    if n == 0:
        return 0.0
    return -sum(c * math.log2(c / n) for c in Counter(key).values())


def check_key(key: bytes, field: str) -> bytes:
    """``key``, or ConfigError(field) when it is weak: fewer than ``MIN_DISTINCT_BYTES``
    distinct byte values or fewer than ``MIN_KEY_BITS`` bits by ``key_bits``."""
    distinct, bits = len(set(key)), key_bits(key)
    if distinct < MIN_DISTINCT_BYTES or bits < MIN_KEY_BITS:
        raise ConfigError(field, f"a weak key: {len(key)} bytes of {distinct} distinct values, about "
                                 f"{bits:.0f} bits by its byte counts (needs >= {MIN_DISTINCT_BYTES} "
                                 f"distinct values and {MIN_KEY_BITS:.0f} bits); `bilateral keygen` "
                                 f"writes 32 random bytes")
    return key


def write_key_file(path: str | Path | None = None, force: bool = False) -> Path:
    """Write a fresh key to ``path`` (default: ``default_key_path()``, its directory created
    with mode 0700), created with mode 0600 (an existing file only with ``force``, and then
    its mode is set to 0600 first)."""
    if path is None:
        path = default_key_path()
        try:
            path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        except OSError as exc:
            raise UserError(f"cannot create {path.parent}: {exc.strerror}") from None
    path = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if force else os.O_EXCL)
    try:
        fd = os.open(path, flags, 0o600)
    except FileExistsError:
        raise UserError(f"{path} exists (--force replaces it)") from None
    except OSError as exc:
        raise UserError(f"cannot write {path}: {exc.strerror}") from None
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, (generate_key() + "\n").encode())
    finally:
        os.close(fd)
    return path


def _mode_problems(mode: int) -> list[str]:
    """What the group and other bits of ``mode`` allow, in words."""
    out = []
    for who, shift in (("group", 3), ("others", 0)):
        bits = (mode >> shift) & 7
        can = [w for w, b in (("read", 4), ("written", 2), ("executed", 1)) if bits & b]
        if can:
            out.append(f"can be {' and '.join(can)} by {who}")
    return out


def read_key_file(path: str | Path, field: str = "realtime.key_file") -> bytes:
    """The key in ``path`` (text as ``realtime.key``: ``hex:...`` or at least 16 bytes),
    refused when group or others have any permission on it (readable: they learn the key;
    writable: they can replace it with one they know)."""
    path = Path(path)
    try:
        st = path.stat()
        text = path.read_text().strip()
    except OSError as exc:
        raise ConfigError(field, f"cannot read {path}: {exc.strerror}") from None
    mode = stat.S_IMODE(st.st_mode)
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ConfigError(field, f"{path} {', '.join(_mode_problems(mode))} (mode {mode:o}); chmod 600 {path}")
    try:
        key = key_from_env_or_config(text or None, environ={})
    except ConfigError as exc:
        raise ConfigError(field, f"{path}: {exc.reason}") from None
    if key is None:
        raise ConfigError(field, f"{path} is empty")
    return check_key(key, f"{field} ({path})")


def find_key(realtime, environ=None, default_file: bool = True) -> tuple[bytes | None, str]:
    """``(key, where it came from)`` of a process (see the module docstring); ``(None, "")``
    without one. ``default_file``: also the default key file (and only if
    ``realtime.default_key``, True unless set)."""
    if getattr(realtime, "key_file", ""):
        return read_key_file(realtime.key_file), str(realtime.key_file)
    env = os.environ if environ is None else environ
    key = key_from_env_or_config(realtime.key or None, KEY_ENV, env)
    if key is not None:
        where = "realtime.key" if realtime.key else f"${KEY_ENV}"
        return check_key(key, where), where
    if default_file and getattr(realtime, "default_key", True):
        path = default_key_path(env)
        if path.exists():
            return read_key_file(path, "default key file"), str(path)
    return None, ""


def resolve_key(realtime, environ=None, default_file: bool = True) -> bytes | None:
    """The shared key of a process (see the module docstring), or None."""
    return find_key(realtime, environ, default_file)[0]


def refuse_key_overrides(overrides) -> None:
    """UserError if a ``--set`` gives ``realtime.key``: the command line of a process is
    readable by every user of the host (``/proc/PID/cmdline``, ``ps``) for as long as it runs,
    and stays in the shell's history; a process cannot take it back after the start."""
    from common.dataclass_io import apply_overrides

    for item in overrides or ():
        try:
            rt = apply_overrides({}, [item]).get("realtime")
        except (UserError, ValueError, TypeError):
            continue  # a malformed override: the scenario loader names it
        if isinstance(rt, dict) and "key" in rt:
            raise ConfigError("--set realtime.key", f"a key on the command line can be read by every user of "
                                                    f"this host (/proc/PID/cmdline, ps) and stays in the shell's "
                                                    f"history: put it in a key file (`bilateral keygen [FILE]`, "
                                                    f"then --key-file FILE or realtime.key_file) or in ${KEY_ENV}")


def pin_key_file(realtime):
    """``realtime`` with ``key_file`` absolute (``~`` expanded, relative to this process's
    working directory): resolved once by the process the user started, so that the
    children it starts elsewhere read the same file."""
    kf = getattr(realtime, "key_file", "")
    if not kf:
        return realtime
    return dataclasses.replace(realtime, key_file=os.path.abspath(os.path.expanduser(kf)))


def require_key(name: str, realtime, insecure: bool, environ=None):
    """For ``bilateral master|slave|netem``: ``(realtime, key, where)`` with the key pinned
    (a key found in the default key file becomes ``key_file``, so that every later read in
    this process gets the same one). Without a key: UserError unless ``insecure``; with
    ``insecure`` and a key given: UserError (it would mean two different things)."""
    realtime = pin_key_file(realtime)
    if insecure:
        key, where = find_key(realtime, environ, default_file=False)
        if key is not None:
            raise UserError(f"--insecure with a key given ({where}): leave one out")
        return dataclasses.replace(realtime, default_key=False), None, ""
    key, where = find_key(realtime, environ)
    if key is None:
        raise UserError(f"no key for the state packets: `bilateral keygen` writes one to {default_key_path(environ)}, "
                        f"which every process of this user reads; or give --key-file FILE (realtime.key_file) or "
                        f"${KEY_ENV}. --insecure runs without one (anything that reaches this Zenoh network "
                        f"can then steer the arm)")
    if where not in (realtime.key_file, "realtime.key", f"${KEY_ENV}"):
        realtime = dataclasses.replace(realtime, key_file=where)  # the default key file
    return realtime, key, where


def _host(endpoint: str) -> str:
    """The host of ``tcp/HOST:PORT`` (``[v6]`` brackets removed)."""
    rest = endpoint.split("/", 1)[-1]
    rest = rest.split("#", 1)[0]
    if rest.startswith("["):
        return rest[1:rest.index("]")] if "]" in rest else rest
    return rest.rsplit(":", 1)[0]


def is_loopback(endpoint: str) -> bool:
    host = _host(endpoint)
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def beyond_loopback(zcfg) -> list[str]:
    """Why this Zenoh configuration may reach beyond this machine (empty: loopback only)."""
    why = [ep for ep in tuple(zcfg.listen) + tuple(zcfg.connect) if not is_loopback(ep)]
    if zcfg.multicast_scouting:
        why.append("multicast scouting")
    if zcfg.zenoh_config_file:
        why.append(f"zenoh config {zcfg.zenoh_config_file}")
    return why


def key_policy(name: str, key: bytes | None, zcfg, insecure: bool) -> str | None:
    """None with a key; else the one line to print, or UserError without ``insecure``
    (``require_key`` refuses first)."""
    if key is not None:
        return None
    why = beyond_loopback(zcfg)
    if not insecure:
        raise UserError("no key for the state packets: see `bilateral keygen`, or --insecure")
    where = f"beyond loopback ({', '.join(why)})" if why else "on loopback"
    return (f"no key (--insecure): state packets are not authenticated {where}; anything that reaches "
            f"this Zenoh network can send them (bounded only by the limits)")


def add_key_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("authentication")
    g.add_argument("--key-file", default=None, metavar="FILE",
                   help="the shared key of the state packets (bilateral keygen writes one; default: "
                        "realtime.key_file, realtime.key, $BILATERAL_KEY, then the default key file "
                        "$XDG_CONFIG_HOME/bilateral/key or ~/.config/bilateral/key)")
    g.add_argument("--insecure", action="store_true",
                   help="run without a key (refused otherwise, on loopback too)")


# ---------------------------------------------------------------- bilateral keygen

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE", nargs="?", default=None,
                        help="where to write the key (created with mode 0600; default: the default key "
                             "file, $XDG_CONFIG_HOME/bilateral/key or ~/.config/bilateral/key, which every "
                             "process of this user reads when given no other key)")
    parser.add_argument("--force", action="store_true", help="replace an existing file")


def run(args: argparse.Namespace) -> int:
    path = write_key_file(args.file, args.force)
    if args.file is None:
        print(f"bilateral keygen: wrote a fresh key to {path} (mode 0600); master, slave and netem started "
              f"by this user read it when given no other key")
    else:
        print(f"bilateral keygen: wrote a fresh key to {path} (mode 0600); give every process "
              f"--key-file {os.path.abspath(path)}, or set realtime.key_file")
    return 0
