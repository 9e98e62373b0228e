"""`python -m common.tools.bench` == `bilateral bench`; with ``--child``, one of the bench's child processes."""
import sys

from common.tools.bench.packet_path import _child_pub, _child_sub
from common.tools.bench.realtime import _child_floor
from common.tools.bench.traffic_floor import _child_traffic


def child_main(argv: list[str]) -> int:
    if argv[0] == "floor":
        return _child_floor(argv[1] == "1", float(argv[2]), float(argv[3]), float(argv[4]))
    if argv[0] == "traffic":
        role, ports, prefix, fifo, delay_ms, warmup_s, dur = argv[1:8]
        return _child_traffic(role, [int(p) for p in ports.split(",")], prefix, fifo == "1", float(delay_ms),
                              float(warmup_s), float(dur))
    role, mode, ep, key, dur = argv[:5]
    if role == "pub":
        return _child_pub(mode, ep, key, float(dur))
    return _child_sub(mode, ep, key, float(dur), argv[5])


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        sys.exit(child_main(sys.argv[2:]))
    from common.cli import main

    sys.exit(main(["bench", *sys.argv[1:]]))
