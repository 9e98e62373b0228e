"""`bilateral slave`: the slave arm in real time (environment force: slave.environment)."""
from __future__ import annotations

import argparse

from common.runtime import shell
from slave.parts import PARTS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    shell.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    return shell.run_side(args, PARTS)
