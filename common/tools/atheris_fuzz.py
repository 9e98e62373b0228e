"""Coverage-guided fuzzing (atheris, libFuzzer for Python) of everything a stranger can feed in.

Targets (``TARGETS``), each a function of one byte string that raises only on a bug:
- ``packet``: state packets into the receiving ``Link`` (no key / key, latest / playout)
  after a valid stream. The first byte picks the lane (bits 0-1), the other packet size
  (bit 3: tagged chunks to a keyless link, untagged to a keyed one), asks the target to fix
  the chunks (bit 2: magic, version, TAG flag, CRC and tag made right, so the fuzzer's body
  reaches the side, tag, finiteness and link checks, not only the CRC), to put their sample
  time near now (bit 4), and the time between them (bits 5-7). The chunk sizes are the
  packet module's. Every reference must be finite.
- ``netem_text``: tc-netem text -> ``Impairment.from_netem``, then an emulator with it.
- ``netem_config``: a ``netem/config`` JSON message -> ``parse_config_message``.
- ``operator``: ``master/operator`` JSON messages -> the master's force source, then its
  force on the arm: finite and within ``operator.max_force_n``. (Found at once: the drag
  spring's force had no bound; a stiffness of 1e300 made it infinite.)
- ``scenario``: scenario TOML -> ``Scenario``.
A ``UserError`` (``ConfigError``) is the expected answer to bad input; anything else raised
is a crash.

``bilateral fuzz --target T --seconds N`` runs one target in a child process (libFuzzer
needs the process) on a copy of its saved corpus (``tests/fuzz_corpus/T``), and prints
the executions, the coverage libFuzzer reached (edges ``cov`` and features ``ft``) and
whether it crashed; a crash's input is written to ``--artifacts``. Long runs: ``--runs``,
``--seconds``, or ``python -m common.tools.atheris_fuzz T [libFuzzer flags] [corpus dir]``.
"""
from __future__ import annotations

import argparse
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
CORPUS = ROOT / "tests" / "fuzz_corpus"
H_NS = 1_000_000
KEY = b"atheris-fuzz-key-0123456789abcdef"


# ---------------------------------------------------------------------------- targets

def _packet_target(outcomes: dict | None = None):
    """The ``packet`` target; ``outcomes``: a dict that counts what the link did with each
    fuzzed chunk (``accepted`` or the drop reason; the valid stream before them not counted)."""
    import hmac
    import struct
    import zlib

    from common.wire.link import Link, LinkConfig
    from common.wire.packet import (
        CRC_OFFSET,
        FLAG_TAG,
        MAGIC,
        OFFSETS,
        PACKET_SIZE,
        TAG_SIZE,
        TAGGED_PACKET_SIZE,
        VERSION,
        Codec,
        Side,
        StatePacket,
    )

    lanes = (("latest", None), ("playout", None), ("latest", KEY), ("playout", KEY))
    t0 = 10_000_000_000
    flags_at = OFFSETS["flags"]
    t_at = OFFSETS["sample_time_ns"]

    def stream(key):
        codec = Codec(key)
        return [codec.encode(StatePacket(Side.MASTER, 100 + j, j, t0 + j * H_NS,
                                         (0.5 + 1e-4 * j, 0.3, 0.2, 0.1, 0.0, 0.0), 0, 77)) for j in range(8)]

    streams = {k: stream(k) for k in (None, KEY)}

    def fix(b: bytearray, key) -> bytes:
        """The fuzzer's bytes with the header, the TAG flag, the CRC and (with a key) the tag
        made right for the chunk's length, so that what the fuzzer wrote in the body meets the
        checks after them (side, tag, finite values, the link's)."""
        if len(b) >= PACKET_SIZE:
            b[:len(MAGIC) + 1] = MAGIC + bytes([VERSION])
            tagged = len(b) >= TAGGED_PACKET_SIZE
            flags = int.from_bytes(b[flags_at:flags_at + 2], "little")
            flags = (flags | FLAG_TAG) if tagged else (flags & ~FLAG_TAG)
            b[flags_at:flags_at + 2] = flags.to_bytes(2, "little")
            b[CRC_OFFSET:PACKET_SIZE] = struct.pack("<I", zlib.crc32(bytes(b[:CRC_OFFSET])))
            if tagged and key is not None:  # without a key the tag stays: unexpected_tag
                b[PACKET_SIZE:TAGGED_PACKET_SIZE] = hmac.digest(key, bytes(b[:PACKET_SIZE]), "sha256")[:TAG_SIZE]
        return bytes(b)

    def target(data: bytes) -> None:
        if not data:
            return
        ctl, body = data[0], data[1:]
        mode, key = lanes[ctl & 3]
        # small windows: the same logic, a cheaper link per input
        link = Link(LinkConfig(mode=mode, playout_delay_ms=5.0, seq_window=64, delay_window=64,
                               playout_buffer_size=64), 1e-3, Side.MASTER, key)
        now = t0
        for j, pkt in enumerate(streams[key]):
            now = t0 + j * H_NS + 2 * H_NS
            link.receive(pkt, now)
            link.reference(now)
        # chunks of the lane's packet size (bit 3: the other one: a tag where none is expected,
        # or none where one is)
        size = TAGGED_PACKET_SIZE if (key is not None) != bool(ctl & 8) else PACKET_SIZE
        chunks = [body[i:i + size] for i in range(0, len(body), size)] or [b""]
        for k, chunk in enumerate(chunks[:16]):
            b = bytearray(chunk)
            if ctl & 4:  # the fuzzer's bytes as a well-formed packet (fix)
                # a sample time near now, from a byte of the chunk, keeps the link's logic in reach
                if ctl & 16 and len(b) >= t_at + 8:
                    b[t_at:t_at + 8] = struct.pack("<q", now + (b[t_at + 7] - 128) * H_NS)
                chunk = fix(b, key)
            now += H_NS * (1 + (ctl >> 5))
            if outcomes is None:
                link.receive(chunk, now)
            else:
                dropped = dict(link.dropped)
                if link.receive(chunk, now):
                    outcomes["accepted"] = outcomes.get("accepted", 0) + 1
                for r, v in link.dropped.items():
                    if v != dropped[r]:
                        outcomes[r] = outcomes.get(r, 0) + 1
            ref = link.reference(now)
            for v in ref.x_d_tuple + ref.x_d_next_tuple:
                if not math.isfinite(v):
                    raise AssertionError(f"non-finite reference {ref}")
        assert link.dropped["internal_error"] == 0
        assert link.received == link.accepted + sum(link.dropped.values())

    return target


def packet_seeds() -> dict[str, bytes]:
    """The saved corpus of the ``packet`` target (``tests/fuzz_corpus/packet``): each a control
    byte and packets that continue its lane's stream, arriving 2 ms after their sample time:
    raw, fixed, with the sample time near now, tagged and not, a sequence jump, the force
    channel and the SAFE flag, a tagged packet to the keyless link."""
    from common.wire.packet import FLAG_SAFE_STATE, OFFSETS, Codec, Side, StatePacket

    t0 = 10_000_000_000

    def pkts(ctl: int, *extra: dict) -> bytes:
        key = KEY if ctl & 2 else None
        if ctl & 8:  # the other size
            key = None if key is not None else KEY
        out = bytes([ctl])
        for k, kw in enumerate(extra):
            j = 8 + k  # after the target's stream of 8; it arrives at t0 + (10 + k) ms
            f = dict(side=Side.MASTER, seq=100 + j, sample_index=j, sample_time_ns=t0 + j * H_NS,
                     x=(0.5 + 1e-4 * j, 0.3, 0.2, 0.1, 0.0, 0.0), flags=0, session=77)
            f.update(kw)
            b = bytearray(Codec(key).encode(StatePacket(**f)))
            if ctl & 16:  # the target sets the time to its previous now + (this byte - 128) ms
                b[OFFSETS["sample_time_ns"] + 7] = 128 - 1  # the time of the step before arrival
            out += bytes(b)
        return out

    channel = dict(force=(1.5, -2.0, 0.25), wave=(0.5, -0.5), energy_j=0.75, flags=FLAG_SAFE_STATE)
    return {"seed0": pkts(0x00, {}), "seed1": pkts(0x14, {}, {}), "seed2": pkts(0x06, {}, {}),
            "seed3": pkts(0x15, {}, dict(seq=5100)), "seed4": pkts(0x17, channel),
            "seed5": pkts(0x0c, {}),
            # the other side's packet (wrong_side): reached by a seed, not by chance
            "seed6": pkts(0x00, dict(side=Side.SLAVE))}


def _netem_text_target():
    from common.errors import UserError
    from netem.core import Emulator, Impairment

    def target(data: bytes) -> None:
        try:
            imp = Impairment.from_netem(data.decode("utf-8", "replace"))
        except UserError:
            return
        em = Emulator(imp, 1)
        for k in range(5):
            em.send(b"x" * 84, k * H_NS)
        em.poll(10 * 10**9)
        em.stats()

    return target


def _netem_config_target():
    from common.errors import UserError
    from netem.core import Impairment
    from netem.relay import parse_config_message

    current = {"m2s": Impairment(), "s2m": Impairment()}

    def target(data: bytes) -> None:
        try:
            parse_config_message(data, current)
        except UserError:
            return

    return target


def _operator_target():
    import numpy as np

    from common.parts import side_parts
    from common.plant.arm import Arm
    from common.scenario import load_scenario

    sc = load_scenario("paper")
    arm = Arm(sc.arm, sc.h_s, "master")
    limit = np.array(sc.operator.max_force_n)
    parts = side_parts("master")

    def target(data: bytes) -> None:
        src = parts.force_source(sc)
        for msg in data.split(b"\n")[:4]:
            src.handle(msg)
            f = np.asarray(src.force(arm))
            if not (np.all(np.isfinite(f)) and np.all(np.abs(f) <= limit)):
                raise AssertionError(f"operator force {f} beyond the limit {limit}")

    return target


def _scenario_target():
    import tomllib

    from common.dataclass_io import from_dict
    from common.errors import UserError
    from common.scenario import Scenario

    def target(data: bytes) -> None:
        try:
            d = tomllib.loads(data.decode("utf-8", "replace"))
        except tomllib.TOMLDecodeError:
            return
        try:
            from_dict(Scenario, d)
        except UserError:
            return

    return target


TARGETS = {"packet": _packet_target, "netem_text": _netem_text_target, "netem_config": _netem_config_target,
           "operator": _operator_target, "scenario": _scenario_target}


def target(name: str, **kw):
    """The target function ``name`` (uninstrumented: for corpus replays in tests); ``kw``
    goes to its factory (``packet``: ``outcomes``)."""
    return TARGETS[name](**kw)


# ---------------------------------------------------------------------------- the libFuzzer child

def fuzz_main(argv: list[str]) -> None:
    """``python -m common.tools.atheris_fuzz TARGET [libFuzzer args]``: never returns."""
    import atheris

    if not argv or argv[0] not in TARGETS:
        sys.exit(f"usage: python -m common.tools.atheris_fuzz {{{','.join(TARGETS)}}} [libFuzzer args]")
    name = argv[0]
    # the numba kernels first, uninstrumented: numba cannot compile atheris's probes
    import common.control.side  # noqa: F401
    import common.wire.limiter  # noqa: F401
    with atheris.instrument_imports(include=["common", "netem", "master", "slave"]):
        fn = TARGETS[name]()  # imports what it uses (the master's pieces through the entry points)
    atheris.Setup([sys.argv[0]] + argv[1:], fn)
    atheris.Fuzz()


# ---------------------------------------------------------------------------- bilateral fuzz

_DONE = re.compile(r"#(\d+)\s+DONE\s+cov: (\d+) ft: (\d+)")
_PROGRESS = re.compile(r"#(\d+)\s+\w+\s+cov: (\d+) ft: (\d+)")
_STAT = re.compile(r"stat::(\w+):\s+(\d+)")


def parse_output(text: str) -> dict:
    """Executions, coverage and a crash flag from libFuzzer's stderr."""
    out: dict = {"executions": None, "cov": None, "ft": None, "crashed": False}
    for m in _PROGRESS.finditer(text):
        out["executions"], out["cov"], out["ft"] = int(m.group(1)), int(m.group(2)), int(m.group(3))
    m = None
    for m in _DONE.finditer(text):
        pass
    if m is not None:
        out["executions"], out["cov"], out["ft"] = int(m.group(1)), int(m.group(2)), int(m.group(3))
    stats = {k: int(v) for k, v in _STAT.findall(text)}
    if "number_of_executed_units" in stats:
        out["executions"] = stats["number_of_executed_units"]
    out["exec_per_s"] = stats.get("average_exec_per_sec")
    out["crashed"] = any(s in text for s in ("ERROR: libFuzzer", "Uncaught Python exception",
                                             "== ERROR", "deadly signal"))
    return out


def run_target(name: str, seconds: float | None = None, runs: int | None = None,
               corpus: Path | None = None, artifacts: Path | None = None, max_len: int = 4096) -> dict:
    """One libFuzzer run of ``name`` in a child process; ``corpus``: a directory the run
    reads and adds to (default: a temporary copy of the saved corpus)."""
    tmp = None
    if corpus is None:
        tmp = tempfile.TemporaryDirectory(prefix=f"bilateral-fuzz-{name}-")
        corpus = Path(tmp.name) / "corpus"
        saved = CORPUS / name
        if saved.is_dir():
            shutil.copytree(saved, corpus)
        else:
            corpus.mkdir()
    artifacts = Path(artifacts or (tmp.name if tmp else corpus.parent))
    artifacts.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "common.tools.atheris_fuzz", name, f"-max_len={max_len}",
           "-print_final_stats=1", f"-artifact_prefix={artifacts}/", "-timeout=10", "-rss_limit_mb=4096"]
    if seconds is not None:
        cmd.append(f"-max_total_time={max(1, int(math.ceil(seconds)))}")
    if runs is not None:
        cmd.append(f"-runs={runs}")
    cmd.append(str(corpus))
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    try:
        p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True,
                           timeout=None if seconds is None else seconds + 120)
        res = parse_output(p.stderr)
        res["returncode"] = p.returncode
        res["crashed"] = res["crashed"] or p.returncode != 0
        res["crash_inputs"] = sorted(str(f) for f in artifacts.glob("crash-*"))
        res["log_tail"] = p.stderr[-3000:] if res["crashed"] else ""
        res["corpus_files"] = sum(1 for _ in corpus.iterdir())
        if res["crash_inputs"] and tmp is not None:  # keep them past the temporary directory
            keep = Path.cwd() / "fuzz-crashes"
            keep.mkdir(exist_ok=True)
            res["crash_inputs"] = [shutil.copy(f, keep) for f in res["crash_inputs"]]
    finally:
        if tmp is not None:
            tmp.cleanup()
    res["target"] = name
    return res


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--target", choices=sorted(TARGETS) + ["all"], default="all")
    parser.add_argument("--seconds", type=float, default=10.0, help="per target (default 10)")
    parser.add_argument("--runs", type=int, default=None, help="stop after this many executions per target")
    parser.add_argument("--corpus", default=None, metavar="DIR",
                        help="corpus directory to read and grow (default: a copy of tests/fuzz_corpus/T)")
    parser.add_argument("--artifacts", default=None, metavar="DIR", help="where crash inputs go")


def run(args: argparse.Namespace) -> int:
    try:
        import atheris  # noqa: F401
    except ImportError:
        print("bilateral fuzz: needs atheris (pip install atheris, or the [test] extra)", file=sys.stderr)
        return 2
    names = sorted(TARGETS) if args.target == "all" else [args.target]
    bad = 0
    for name in names:
        r = run_target(name, None if args.runs and not args.seconds else args.seconds, args.runs,
                       Path(args.corpus) if args.corpus else None,
                       Path(args.artifacts) if args.artifacts else None)
        status = "CRASH" if r["crashed"] else "ok"
        print(f"bilateral fuzz: {name:13s} {status:5s} executions {r['executions']}, "
              f"{r['exec_per_s']}/s, coverage {r['cov']} edges, {r['ft']} features, corpus {r['corpus_files']}"
              + (f"; crash input {r['crash_inputs']}" if r["crash_inputs"] else ""), flush=True)
        if r["crashed"]:
            bad += 1
            print(r["log_tail"], file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    fuzz_main(sys.argv[1:])
