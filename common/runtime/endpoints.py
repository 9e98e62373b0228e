"""Default Zenoh endpoints of the four processes, and each process's Zenoh config from flags.

Default endpoints (peer mode, loopback, multicast scouting off): each process
listens on its own port and connects to the others', so `bilateral master` and
`bilateral slave` (and `bilateral netem`, `bilateral dashboard`) in separate
terminals find each other with no flags:

    master tcp/127.0.0.1:7451   slave 7452   netem 7453   dashboard 7454

``--listen``/``--connect`` replace these; ``--base-port`` shifts all four.
"""
from __future__ import annotations

import argparse
import dataclasses

from common.errors import ConfigError

DEFAULT_BASE_PORT = 7451


PROCESS_ORDER = ("master", "slave", "netem", "dashboard")


def default_port(name: str, base_port: int = DEFAULT_BASE_PORT) -> int:
    return base_port + PROCESS_ORDER.index(name)


def default_endpoints(name: str, base_port: int = DEFAULT_BASE_PORT,
                      host: str = "127.0.0.1") -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(listen, connect) of process ``name`` in the default loopback scheme."""
    listen = (f"tcp/{host}:{default_port(name, base_port)}",)
    connect = tuple(f"tcp/{host}:{default_port(o, base_port)}" for o in PROCESS_ORDER if o != name)
    return listen, connect


def add_endpoint_defaults_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--base-port", type=int, default=DEFAULT_BASE_PORT, metavar="PORT",
                        help=f"default endpoints: master PORT, slave PORT+1, netem PORT+2, dashboard "
                             f"PORT+3 on 127.0.0.1 (default {DEFAULT_BASE_PORT}); --listen/--connect "
                             f"replace them")


def zenoh_config_for(name: str, args: argparse.Namespace, base):
    """ZenohConfig for process ``name``: scenario's [zenoh], then flags, then the default
    loopback endpoints where neither gave any (peer mode only)."""
    from common.runtime.transport import zenoh_config_from_args

    cfg = zenoh_config_from_args(args, base)
    base_port = getattr(args, "base_port", DEFAULT_BASE_PORT)
    if not (1 <= base_port <= 65535 - len(PROCESS_ORDER)):
        raise ConfigError("--base-port", f"must be a TCP port, got {base_port}")
    if cfg.mode == "peer" and not cfg.zenoh_config_file:
        listen, connect = default_endpoints(name, base_port)
        changes = {}
        if not cfg.listen:
            changes["listen"] = listen
        if not cfg.connect:
            changes["connect"] = connect
        cfg = dataclasses.replace(cfg, **changes)
    return cfg
