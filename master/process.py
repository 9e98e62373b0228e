"""`bilateral master`: the master arm in real time (operator force: master.operator)."""
from __future__ import annotations

import argparse

from common import node


def add_arguments(parser: argparse.ArgumentParser) -> None:
    node.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    return node.run_side(args, "master")
