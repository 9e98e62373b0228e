"""`bilateral` entry point: one console script, one subcommand per tool.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and
``run(args) -> int``; modules are imported only when their subcommand runs, so
``bilateral sim`` never imports Zenoh or Viser.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from common.errors import UserError

# name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "sim": ("common.tools.sim_cli", "lockstep closed-loop simulation on a virtual clock"),
    "master": ("master.process", "run the master arm in real time"),
    "slave": ("slave.process", "run the slave arm in real time"),
    "netem": ("netem.relay", "network emulator relay between the two sides"),
    "router": ("common.runtime.router", "a Zenoh router for multi-host setups"),
    "dashboard": ("common.dashboard.app", "Viser web dashboard of both sides"),
    "demo": ("common.tools.demo", "start master, slave, netem and dashboard together"),
    "stress": ("common.tools.stress.cli", "sweep network conditions x controllers in lockstep"),
    "bench": ("common.tools.bench.cli", "benchmarks: per-step cost, lockstep speed, real time"),
    "keygen": ("common.runtime.auth", "write a fresh key file (mode 0600) for --key-file"),
    "fuzz": ("common.tools.atheris_fuzz", "coverage-guided fuzzing (atheris) of what a stranger can send"),
}


def _load(name: str):
    module_name = SUBCOMMANDS[name][0]
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name == module_name:
            return None
        raise


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bilateral",
        description="Networked bilateral teleoperation (AESO + DSMC) over Zenoh.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    wanted = argv[0] if argv and argv[0] in SUBCOMMANDS else None
    for name, (_, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == wanted:
            module = _load(name)
            if module is None:
                p.set_defaults(_missing=name)
            else:
                module.add_arguments(p)
                p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    if getattr(args, "_missing", None):
        print(f"bilateral: '{args._missing}' is not available in this build", file=sys.stderr)
        return 2
    try:
        return int(args._run(args) or 0)
    except UserError as exc:
        print(f"bilateral {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
