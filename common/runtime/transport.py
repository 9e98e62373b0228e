"""Zenoh sessions from one typed config, the project's key expressions, peer liveliness.

Every process builds its session here from the same flags (``add_zenoh_arguments``),
as the zenoh-python examples do. Defaults: peer mode, explicit endpoints, multicast
scouting off, so a demo on one machine needs neither a router nor a network.

Measured with eclipse-zenoh 1.10 (see tests/test_transport.py):
- a CLIENT whose router refuses its user/password gets an exception from ``zenoh.open``;
- a PEER whose password is refused opens fine and silently reaches nobody. So every
  process declares a liveliness token ``bilateral/<session>/alive/<name>`` and waits
  for its peers' tokens (``ensure_peer``) to say clearly within seconds what is wrong;
- a peer whose ``connect`` endpoint is not up yet keeps retrying in the background
  (zenoh's backoff grows to several seconds; ``connect_retry_max_ms`` caps it at 1 s),
  so processes may start in any order;
- a liveliness token lives as long as its Python object: keep a reference.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import random
import re
import socket
import tempfile
import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal, Mapping, Sequence

from common.errors import ConfigError, UserError

if TYPE_CHECKING:  # zenoh is imported lazily: `bilateral sim` never loads it
    import zenoh

PASSWORD_ENV = "BILATERAL_ZENOH_PASSWORD"
DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"

# Zenoh runs five tokio runtimes (rx with two worker threads, tx, net, acc, app), each with its
# own threads, and a paced message wakes several of them in turn; on a VM every wake-up costs
# CPU. So all five are handed over to one worker thread, as zenoh-runtime documents: fewer
# threads wake per message, with fewer context switches and less CPU (measured: see
# common/tools/bench/BENCHMARKS.md, "Runtime, transport and loops"). A user's own
# ZENOH_RUNTIME wins. Zenoh reads it when its first session opens, so set it before that.
ZENOH_RUNTIME_ENV = "ZENOH_RUNTIME"
ZENOH_RUNTIME_DEFAULT = ("(rx: (worker_threads: 1), tx: (handover: rx), net: (handover: rx), "
                         "acc: (handover: rx), app: (handover: rx))")


def import_zenoh():
    """``zenoh``, with the project's runtime threads unless the user set ZENOH_RUNTIME."""
    os.environ.setdefault(ZENOH_RUNTIME_ENV, ZENOH_RUNTIME_DEFAULT)
    import zenoh

    return zenoh


# One key-expression chunk: no '/', no wildcards or reserved characters.
_CHUNK_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")
# "<protocol>/<address>[?<metadata>][#<config>]", e.g. tcp/127.0.0.1:7447
_ENDPOINT_RE = re.compile(r"^[a-z][a-z0-9+\-]*/\S+$")


def _check_chunk(field_name: str, value: str) -> None:
    if not _CHUNK_RE.match(value):
        raise ConfigError(field_name, f"must be letters, digits, '_', '.' or '-', got {value!r}")


@dataclass(frozen=True)
class ZenohConfig:
    # peer: talk directly (default, no router); client: through a router; router: be one
    mode: Literal["peer", "client", "router"] = "peer"
    # endpoints to dial, e.g. tcp/127.0.0.1:7447 (peers keep retrying until they answer)
    connect: tuple[str, ...] = ()
    # endpoints to accept connections on; empty = none (the file's, if one is given)
    listen: tuple[str, ...] = ()
    # key prefix bilateral/<session>/: several experiments can share one network
    session: str = "default"
    # a full zenoh JSON5 config as the base; mode and scouting here always override it,
    # connect/listen only when non-empty
    zenoh_config_file: str | None = None
    # off: only explicit endpoints, nothing found by chance on the LAN
    multicast_scouting: bool = False
    # user/password authentication (transport/auth/usrpwd); both or neither
    user: str | None = None
    # prefer the BILATERAL_ZENOH_PASSWORD environment variable to a file or a flag
    password: str | None = field(default=None, repr=False)
    # "user:password" lines accepted from incoming connections (routers, listening peers);
    # without it a session with user/password accepts exactly that user
    users_file: str | None = None
    # cap on the retry period of unanswered connect endpoints: a process started before
    # its peer finds it within about this long (zenoh's own backoff grows to seconds)
    connect_retry_max_ms: int = 1000
    # zenoh HLC timestamps on every sample (Sample.timestamp is None in peer mode otherwise)
    timestamping: bool = False

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client", "router"):
            raise ConfigError("mode", f"must be 'peer', 'client' or 'router', got {self.mode!r}")
        for name in ("connect", "listen"):
            endpoints = getattr(self, name)
            if isinstance(endpoints, (list, str)):  # accept a list (or one string) from code
                endpoints = (endpoints,) if isinstance(endpoints, str) else tuple(endpoints)
                object.__setattr__(self, name, endpoints)
            for ep in endpoints:
                if not isinstance(ep, str) or not _ENDPOINT_RE.match(ep):
                    raise ConfigError(name, f"endpoint must look like tcp/127.0.0.1:7447, got {ep!r}")
        _check_chunk("session", self.session)
        if (self.user is None) != (self.password is None):
            missing = "password" if self.password is None else "user"
            raise ConfigError(
                missing, f"user and password go together (password: --password or ${PASSWORD_ENV})"
            )
        if self.user is not None and (not self.user or ":" in self.user):
            raise ConfigError("user", "must be non-empty and contain no ':'")
        if self.password is not None and not self.password:
            raise ConfigError("password", "must not be empty")
        if not isinstance(self.connect_retry_max_ms, int) or self.connect_retry_max_ms < 10:
            raise ConfigError("connect_retry_max_ms", f"must be an integer >= 10, got {self.connect_retry_max_ms!r}")
        if self.mode == "client" and not self.connect and not self.zenoh_config_file:
            raise ConfigError("connect", "client mode needs the router's endpoint (--connect)")

    def describe(self) -> str:
        """One line for logs: mode, endpoints, auth (never the password)."""
        parts = [self.mode, f"session {self.session}"]
        if self.listen:
            parts.append("listen " + ", ".join(self.listen))
        if self.connect:
            parts.append("connect " + ", ".join(self.connect))
        parts.append(f"user {self.user}" if self.user else "no auth")
        if self.multicast_scouting:
            parts.append("multicast scouting")
        return "; ".join(parts)


# ---------------------------------------------------------------------------- CLI flags


def add_zenoh_arguments(parser: argparse.ArgumentParser, *, with_mode: bool = True) -> None:
    """The standard Zenoh flags; every default is None so only given flags override."""
    g = parser.add_argument_group("zenoh")
    if with_mode:
        g.add_argument("--mode", choices=("peer", "client", "router"), default=None,
                       help="peer (default, no router needed), client (through a router) or router")
    g.add_argument("-e", "--connect", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("-l", "--listen", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/127.0.0.1:7448 (repeatable)")
    g.add_argument("--session", default=None, metavar="NAME",
                   help="experiment name: keys are bilateral/NAME/... (default: default)")
    g.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="a zenoh JSON5 config file used as the base")
    g.add_argument("--multicast-scouting", action=argparse.BooleanOptionalAction, default=None,
                   help="discover peers by UDP multicast (default: off)")
    g.add_argument("--user", default=None, help="user name for zenoh user/password auth")
    g.add_argument("--password", default=None,
                   help=f"password for --user (better: the environment variable {PASSWORD_ENV})")
    g.add_argument("--users-file", default=None, metavar="FILE",
                   help="'user:password' lines accepted from incoming connections")


def zenoh_config_from_args(args: argparse.Namespace, base: ZenohConfig | None = None) -> ZenohConfig:
    """``base`` with the flags that were given (and the password env variable) applied."""
    base = base or ZenohConfig()
    changes: dict = {}
    for flag, name in (("mode", "mode"), ("session", "session"), ("zenoh_config", "zenoh_config_file"),
                       ("multicast_scouting", "multicast_scouting"), ("user", "user"),
                       ("users_file", "users_file")):
        value = getattr(args, flag, None)
        if value is not None:
            changes[name] = value
    for name in ("connect", "listen"):
        value = getattr(args, name, None)
        if value is not None:
            changes[name] = tuple(value)
    password = getattr(args, "password", None)
    if password is None:
        password = os.environ.get(PASSWORD_ENV) or None
    if password is not None:
        changes["password"] = password
    return dataclasses.replace(base, **changes)


# ---------------------------------------------------------------------------- sessions


def _insert(conf: "zenoh.Config", key: str, value_json5: str, what: str | None = None) -> None:
    try:
        conf.insert_json5(key, value_json5)
    except Exception as exc:  # zenoh.ZError: zenoh checks values at insert time
        raise UserError(f"invalid zenoh setting {what or key}: {_short(exc)}") from None


def _short(exc: BaseException) -> str:
    """zenoh errors end with ' at /root/.cargo/...rs:NN.'; keep the message."""
    return re.sub(r"\s+at /\S+\.rs:\d+\.?", "", str(exc)).strip()


def build_zenoh_config(
    cfg: ZenohConfig, *, dictionary_file: str | None = None, extra_json5: Mapping[str, str] = {}
) -> "zenoh.Config":
    """The ``zenoh.Config`` for ``cfg``; ``extra_json5`` maps config keys to JSON5 values."""
    import zenoh

    if cfg.zenoh_config_file:
        try:
            conf = zenoh.Config.from_file(cfg.zenoh_config_file)
        except Exception as exc:
            raise UserError(f"--zenoh-config {cfg.zenoh_config_file}: {_short(exc)}") from None
    else:
        conf = zenoh.Config()
    _insert(conf, "mode", json.dumps(cfg.mode))
    # Explicit endpoints replace zenoh's defaults (which listen on every interface).
    if cfg.connect or not cfg.zenoh_config_file:
        _insert(conf, "connect/endpoints", json.dumps(list(cfg.connect)), f"connect {list(cfg.connect)}")
    if cfg.listen or not cfg.zenoh_config_file:
        _insert(conf, "listen/endpoints", json.dumps(list(cfg.listen)), f"listen {list(cfg.listen)}")
    _insert(conf, "scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    init_ms = min(250, cfg.connect_retry_max_ms)
    _insert(conf, "connect/retry", json.dumps({"period_init_ms": init_ms, "period_max_ms":
            cfg.connect_retry_max_ms, "period_increase_factor": 2.0}))
    if cfg.timestamping:
        _insert(conf, "timestamping/enabled", "true")
    if cfg.user is not None:
        _insert(conf, "transport/auth/usrpwd/user", json.dumps(cfg.user))
        _insert(conf, "transport/auth/usrpwd/password", json.dumps(cfg.password))
    dictionary = cfg.users_file or dictionary_file
    if dictionary:
        _insert(conf, "transport/auth/usrpwd/dictionary_file", json.dumps(dictionary))
    for key, value in extra_json5.items():
        _insert(conf, key, value)
    return conf


def _tcp_reachable(endpoint: str, timeout_s: float = 0.5) -> bool | None:
    """Does something accept TCP at a tcp/host:port endpoint? None if not a tcp endpoint."""
    m = re.match(r"^tcp/(\[[^\]]+\]|[^:/?#]+):(\d+)", endpoint)
    if not m:
        return None
    host = m.group(1).strip("[]")
    try:
        with socket.create_connection((host, int(m.group(2))), timeout=timeout_s):
            return True
    except OSError:
        return False


def _explain_open_failure(cfg: ZenohConfig, exc: BaseException) -> str:
    text = _short(exc)
    if "usrpwd" in text.lower() or "user-password" in text.lower():
        where = f"--users-file {cfg.users_file} (one user:password per line)" if cfg.users_file \
            else "user/password setup"
        return f"{where}: {text}"
    if "listener" in text.lower() or "bind" in text.lower():
        return f"cannot listen on {', '.join(cfg.listen) or 'the configured endpoints'}: {text}"
    if "connect" in text.lower() and cfg.connect:
        reasons = []
        for ep in cfg.connect:
            up = _tcp_reachable(ep)
            if up is True:
                auth = ("wrong user or password, or the router has no auth configured" if cfg.user
                        else "it requires --user/--password")
                reasons.append(f"{ep} accepts TCP but refused the Zenoh session "
                               f"(user/password: {auth}, or it is not a Zenoh router)")
            elif up is False:
                reasons.append(f"nothing accepts connections at {ep} (is the router running?)")
            else:
                reasons.append(f"{ep} did not answer")
        return f"could not open a Zenoh {cfg.mode} session: " + "; ".join(reasons)
    return f"could not open a Zenoh {cfg.mode} session ({cfg.describe()}): {text}"


def open_session(cfg: ZenohConfig, *, extra_json5: Mapping[str, str] = {}) -> "zenoh.Session":
    """Open a session for ``cfg``; failures raise UserError saying what to check.

    With user/password and no ``users_file``, a peer or router also accepts that same
    user (a one-line dictionary in a private temp file, read by zenoh at open and
    deleted right after), so two peers with the same credentials authenticate each other.
    """
    zenoh = import_zenoh()

    tmp_path = None
    try:
        if cfg.user is not None and cfg.users_file is None and cfg.mode != "client":
            fd, tmp_path = tempfile.mkstemp(prefix="bilateral-zenoh-users-", text=True)
            with os.fdopen(fd, "w") as fh:  # mkstemp: mode 0600
                fh.write(f"{cfg.user}:{cfg.password}\n")
        conf = build_zenoh_config(cfg, dictionary_file=tmp_path, extra_json5=extra_json5)
        try:
            return zenoh.open(conf)
        except Exception as exc:  # zenoh.ZError
            raise UserError(_explain_open_failure(cfg, exc)) from None
        except BaseException as exc:  # a Rust panic: pyo3's PanicException is a BaseException
            if type(exc).__name__ != "PanicException":
                raise
            text = _short(exc).split("value: ", 1)[-1]
            if "RuntimeParam" in text:   # zenoh-runtime could not parse the variable
                raise UserError(f"{ZENOH_RUNTIME_ENV}={os.environ.get(ZENOH_RUNTIME_ENV, '')!r} is not a zenoh "
                                f"runtime setting (e.g. {ZENOH_RUNTIME_DEFAULT!r}): {text}") from None
            raise UserError(f"zenoh failed while opening a {cfg.mode} session: {text}") from None
    finally:
        if tmp_path:
            os.unlink(tmp_path)


# ---------------------------------------------------------------------------- keys


class Keys:
    """Key expressions under ``bilateral/<session>/``, one attribute each."""

    __slots__ = ("session", "prefix", "master_state", "slave_state", "net_master_state",
                 "net_slave_state", "master_telemetry", "slave_telemetry", "netem_stats",
                 "netem_config", "master_operator", "control", "alive_prefix")

    def __init__(self, session: str = "default"):
        _check_chunk("session", session)
        self.session = session
        self.prefix = p = f"bilateral/{session}"
        self.master_state = f"{p}/master/state"
        self.slave_state = f"{p}/slave/state"
        self.net_master_state = f"{p}/net/master/state"
        self.net_slave_state = f"{p}/net/slave/state"
        self.master_telemetry = f"{p}/master/telemetry"
        self.slave_telemetry = f"{p}/slave/telemetry"
        self.netem_stats = f"{p}/netem/stats"
        self.netem_config = f"{p}/netem/config"
        self.master_operator = f"{p}/master/operator"
        # run-level control, e.g. {"command": "reset"} (both sides)
        self.control = f"{p}/control"
        self.alive_prefix = f"{p}/alive"

    def state(self, side: str) -> str:
        """``<side>/state``: what ``side`` publishes every step."""
        return getattr(self, f"{side}_state")

    def net_state(self, side: str) -> str:
        """``net/<side>/state``: ``side``'s state after the emulator."""
        return getattr(self, f"net_{side}_state")

    def telemetry(self, side: str) -> str:
        return getattr(self, f"{side}_telemetry")

    @classmethod
    def for_config(cls, cfg: ZenohConfig) -> "Keys":
        return cls(cfg.session)

    def alive(self, name: str) -> str:
        """Liveliness token key of process ``name`` (e.g. 'master', 'slave', 'netem')."""
        _check_chunk("process name", name)
        return f"{self.alive_prefix}/{name}"

    @property
    def alive_all(self) -> str:
        return f"{self.alive_prefix}/*"

    def __repr__(self) -> str:
        return f"Keys({self.session!r})"


# ---------------------------------------------------------------------------- liveliness


def declare_alive(session: "zenoh.Session", keys: Keys, name: str) -> "zenoh.LivelinessToken":
    """Announce this process as ``name``. Keep the returned token referenced: zenoh
    undeclares it when it is garbage collected (or on ``undeclare()`` / session close)."""
    return session.liveliness().declare_token(keys.alive(name))


def wait_for_peers(
    session: "zenoh.Session", keys: Keys, names: Sequence[str], timeout_s: float
) -> list[str]:
    """Wait until every process in ``names`` is alive; return those still missing."""
    import zenoh

    wanted = {keys.alive(n): n for n in names}
    seen: set[str] = set()
    lock = threading.Lock()
    done = threading.Event()

    def on_sample(sample) -> None:
        key = str(sample.key_expr)
        if key in wanted and sample.kind == zenoh.SampleKind.PUT:
            with lock:
                seen.add(key)
                if len(seen) == len(wanted):
                    done.set()

    if not wanted:
        return []
    # history=True also reports tokens that exist already.
    sub = session.liveliness().declare_subscriber(keys.alive_all, on_sample, history=True)
    try:
        done.wait(max(0.0, timeout_s))
    finally:
        sub.undeclare()
    with lock:
        return [n for k, n in wanted.items() if k not in seen]


def wait_for_peer(session: "zenoh.Session", keys: Keys, name: str, timeout_s: float) -> bool:
    """True as soon as process ``name`` is alive; False after ``timeout_s`` without it."""
    return not wait_for_peers(session, keys, [name], timeout_s)


def ensure_peer(
    session: "zenoh.Session",
    keys: Keys,
    names: Sequence[str] | str,
    timeout_s: float,
    what: str | None = None,
    cfg: ZenohConfig | None = None,
) -> None:
    """Raise UserError unless all of ``names`` are alive within ``timeout_s``.

    ``what`` names them for the user (e.g. "the slave"); ``cfg`` adds this process's setup.
    """
    if isinstance(names, str):
        names = [names]
    missing = wait_for_peers(session, keys, names, timeout_s)
    if not missing:
        return
    who = what or ", ".join(missing)
    detail = f" (missing: {', '.join(missing)}; session {keys.session!r})"
    mine = f"; this process: {cfg.describe()}" if cfg is not None else ""
    raise UserError(
        f"could not reach {who} within {timeout_s:g} s{detail}: check --connect/--listen, "
        f"the router, and the password{mine}"
    )


# ---------------------------------------------------------------------------- tests


def _ephemeral_port_range() -> tuple[int, int]:
    """The kernel's range for outgoing connections' source ports (Linux's default otherwise)."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as fh:
            lo, hi = (int(v) for v in fh.read().split())
        return lo, hi
    except (OSError, ValueError):
        return 32768, 60999


def _port_free(port: int, host: str) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_port_block(n: int = 1, host: str = "127.0.0.1", tries: int = 500) -> int:
    """A base port P with P .. P+n-1 free a moment ago, for tests and the bench.

    Drawn at random (other runs share this machine) from 20000 up to the kernel's ephemeral
    range, never inside it: any connection's source port comes from that range, so a port
    from it (bind port 0) can be taken between this check and the listener's bind."""
    eph_lo, eph_hi = _ephemeral_port_range()
    below = range(20000, max(20000, min(eph_lo, 65536) - n + 1))
    above = range(max(20000, eph_hi + 1), 65536 - n + 1)
    bases = below if len(below) >= len(above) else above
    if len(bases) < 100:  # the ephemeral range covers it all: take what there is
        bases = range(20000, 65536 - n + 1)
    rng = random.Random()
    for _ in range(tries):
        p = rng.choice(bases)
        if all(_port_free(p + i, host) for i in range(n)):
            return p
    raise RuntimeError(f"no block of {n} free TCP ports found from {bases.start}")


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago, outside the ephemeral range; for tests."""
    return free_port_block(1, host)


def loopback_endpoint(port: int | None = None) -> str:
    """tcp/127.0.0.1:<port> on a free port unless one is given."""
    return f"tcp/127.0.0.1:{port if port is not None else free_tcp_port()}"
