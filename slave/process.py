"""`bilateral slave`: the slave arm in real time (environment force: slave.environment)."""
from __future__ import annotations

import argparse

from common import node


def add_arguments(parser: argparse.ArgumentParser) -> None:
    node.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    return node.run_side(args, "slave")
