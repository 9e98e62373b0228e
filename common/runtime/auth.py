"""The state packets' shared key: where a process gets it, and when it may run without one.

- ``resolve_key(realtime)``: ``realtime.key_file`` (``--key-file``), else ``realtime.key``,
  else the environment variable ``BILATERAL_KEY`` (how ``bilateral demo`` hands its fresh
  key to its children: never on a command line, never in a file others can read).
- ``write_key_file(path)`` (``bilateral keygen``): 32 random bytes as ``hex:...``, created
  with mode 0600; ``read_key_file`` refuses a file that others may read.
- ``key_policy``: without a key a process says so in one line; with an endpoint beyond
  loopback (or multicast scouting, or a zenoh config file it cannot vouch for) it refuses
  to start unless ``--insecure``.
"""
from __future__ import annotations

import argparse
import ipaddress
import os
import secrets
import stat
from pathlib import Path

from common.errors import ConfigError, UserError
from common.wire.packet import key_from_env_or_config

KEY_ENV = "BILATERAL_KEY"


def generate_key() -> str:
    """A fresh key as text: ``hex:`` and 64 hex digits (32 random bytes)."""
    return "hex:" + secrets.token_hex(32)


def write_key_file(path: str | Path, force: bool = False) -> Path:
    """Write a fresh key to ``path``, created with mode 0600 (an existing file only with
    ``force``, and then its mode is set to 0600 first)."""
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


def read_key_file(path: str | Path, field: str = "realtime.key_file") -> bytes:
    """The key in ``path`` (text as ``realtime.key``: ``hex:...`` or at least 16 bytes)."""
    path = Path(path)
    try:
        st = path.stat()
        text = path.read_text().strip()
    except OSError as exc:
        raise ConfigError(field, f"cannot read {path}: {exc.strerror}") from None
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ConfigError(field, f"{path} can be read by others (mode {stat.S_IMODE(st.st_mode):o}); "
                                 f"chmod 600 it")
    try:
        key = key_from_env_or_config(text or None, environ={})
    except ConfigError as exc:
        raise ConfigError(field, f"{path}: {exc.reason}") from None
    if key is None:
        raise ConfigError(field, f"{path} is empty")
    return key


def resolve_key(realtime, environ=None) -> bytes | None:
    """The shared key of a process (see the module docstring), or None."""
    if getattr(realtime, "key_file", ""):
        return read_key_file(realtime.key_file)
    return key_from_env_or_config(realtime.key or None, KEY_ENV, environ)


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
    """None with a key; else the one line to print, or UserError beyond loopback without
    ``insecure``."""
    if key is not None:
        return None
    why = beyond_loopback(zcfg)
    if why and not insecure:
        raise UserError(f"no key, and this process reaches beyond loopback ({', '.join(why)}): anyone "
                        f"there could send state packets. Give --key-file (see `bilateral keygen`) or "
                        f"--insecure")
    where = "beyond loopback (--insecure)" if why else "on loopback"
    return (f"no key: state packets are not authenticated {where}; anything that reaches this Zenoh "
            f"network can send them (bounded only by the limits). --key-file / bilateral keygen")


def add_key_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("authentication")
    g.add_argument("--key-file", default=None, metavar="FILE",
                   help="the shared key of the state packets (bilateral keygen writes one; "
                        "default: realtime.key_file, realtime.key or $BILATERAL_KEY)")
    g.add_argument("--insecure", action="store_true",
                   help="run without a key even with endpoints beyond loopback")


# ---------------------------------------------------------------- bilateral keygen

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE", help="where to write the key (created with mode 0600)")
    parser.add_argument("--force", action="store_true", help="replace an existing file")


def run(args: argparse.Namespace) -> int:
    path = write_key_file(args.file, args.force)
    print(f"bilateral keygen: wrote a fresh key to {path} (mode 0600); give every process "
          f"--key-file {path}, or set realtime.key_file")
    return 0
