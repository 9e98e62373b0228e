"""`bilateral router`: a Zenoh router for multi-host setups (zenoh-python runs as one).

The arm, emulator and dashboard processes then connect to it as clients
(``--mode client -e tcp/ROUTER:7447``). Optional user/password authentication and an
access-control list (zenoh's JSON5 ``access_control`` format) restrict who may join
and who may publish on which keys.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys
import threading
import time
from pathlib import Path

from common.errors import UserError
from common.runtime.transport import (
    DEFAULT_ROUTER_ENDPOINT,
    ZenohConfig,
    _short,
    add_zenoh_arguments,
    open_session,
    zenoh_config_from_args,
)


def load_acl(path: str | Path) -> str:
    """Read and validate an ACL file; return the ``access_control`` value as JSON.

    The file holds either the ``access_control`` object itself or a zenoh config with
    an ``access_control`` key. zenoh checks the schema strictly (unknown fields and
    variants are rejected), so a valid file here is one zenoh will apply.
    """
    import zenoh

    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise UserError(f"--acl {path}: cannot read: {exc.strerror or exc}") from None
    errors = []
    # 1) the bare access_control object
    probe = zenoh.Config()
    try:
        probe.insert_json5("access_control", text)
        return probe.get_json("access_control")
    except Exception as exc:
        errors.append(_short(exc))
    # 2) a whole zenoh config that contains access_control
    try:
        probe = zenoh.Config.from_json5(text)
        if "access_control" in text:
            return probe.get_json("access_control")
        errors.append("no access_control section")
    except Exception as exc:
        errors.append(_short(exc))
    # Report the error of the form the file most likely meant.
    reason = errors[1] if '"access_control"' in text or "access_control:" in text else errors[0]
    raise UserError(f"--acl {path}: not a valid zenoh access_control config: {reason}")


def acl_warnings(acl_json: str, cfg: ZenohConfig) -> list[str]:
    """Settings that make an otherwise valid ACL not do what its author expects."""
    acl = json.loads(acl_json)
    out = []
    if not acl.get("enabled"):
        out.append("the ACL has enabled: false, so access control is OFF")
    uses_names = any(s.get("usernames") for s in acl.get("subjects") or [])
    if uses_names and not (cfg.user or cfg.users_file):
        out.append("the ACL matches usernames but the router has no --user/--users-file: "
                   "no connection carries a username")
    return out


def router_config(cfg: ZenohConfig) -> ZenohConfig:
    """``cfg`` in router mode, listening on the default endpoint unless told otherwise."""
    cfg = dataclasses.replace(cfg, mode="router")
    if not cfg.listen and not cfg.zenoh_config_file:
        cfg = dataclasses.replace(cfg, listen=(DEFAULT_ROUTER_ENDPOINT,))
    return cfg


def open_router(cfg: ZenohConfig, acl_file: str | Path | None = None, *, acl_json: str | None = None):
    """Open a router-mode session for ``cfg``, with an ACL file (or already loaded JSON)."""
    if acl_json is None and acl_file is not None:
        acl_json = load_acl(acl_file)
    extra = {"access_control": acl_json} if acl_json is not None else {}
    return open_session(router_config(cfg), extra_json5=extra)


def _wait(stop: threading.Event, duration_s: float | None) -> None:
    """Wait for ``stop`` or ``duration_s`` in short slices: a signal may land on one of
    zenoh's threads, and then only a main thread that wakes up runs the Python handler."""
    t_end = None if duration_s is None else time.monotonic() + duration_s
    while not stop.is_set():
        left = 0.1 if t_end is None else min(0.1, t_end - time.monotonic())
        if left <= 0:
            return
        stop.wait(left)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_zenoh_arguments(parser, with_mode=False)
    parser.add_argument("--acl", default=None, metavar="FILE",
                        help="access-control list in zenoh's JSON5 access_control format")
    parser.add_argument("--duration-s", type=float, default=None,
                        help="stop after this many seconds (default: until Ctrl-C / SIGTERM)")


def run(args: argparse.Namespace) -> int:
    cfg = router_config(zenoh_config_from_args(args, ZenohConfig(mode="router")))
    if args.duration_s is not None and args.duration_s < 0:
        raise UserError("--duration-s must be >= 0")
    acl_json = load_acl(args.acl) if args.acl else None

    stop = threading.Event()
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        session = open_router(cfg, acl_json=acl_json)
        try:
            auth = f"user/password ({cfg.users_file or cfg.user})" if (cfg.user or cfg.users_file) else "none"
            print(f"bilateral router: listening on {', '.join(cfg.listen) or '(from --zenoh-config)'}",
                  flush=True)
            if cfg.connect:
                print(f"bilateral router: connecting to {', '.join(cfg.connect)}", flush=True)
            print(f"bilateral router: zid {session.info.zid()}, auth {auth}, "
                  f"acl {args.acl or 'none'}", flush=True)
            for warning in acl_warnings(acl_json, cfg) if acl_json else []:
                print(f"bilateral router: warning: {warning}", file=sys.stderr, flush=True)
            if cfg.listen:
                print(f"bilateral router: clients: --mode client -e {cfg.listen[0]} (from other "
                      f"hosts: this machine's address)", flush=True)
            _wait(stop, args.duration_s)
        finally:
            session.close()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print("bilateral router: stopped", flush=True)
    return 0
