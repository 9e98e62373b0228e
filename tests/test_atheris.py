"""Coverage-guided fuzzing (common.tools.atheris_fuzz): the saved corpus replays without a
crash, a short libFuzzer run per target finds none, and what fuzzing found stays fixed."""
from __future__ import annotations

import random
from pathlib import Path

import pytest

from common.tools import atheris_fuzz as af

CORPUS = Path(__file__).parent / "fuzz_corpus"


@pytest.mark.parametrize("name", sorted(af.TARGETS))
def test_saved_corpus_replays_without_a_crash(name):
    files = sorted((CORPUS / name).iterdir())
    assert files, f"no saved corpus for {name}"
    fn = af.target(name)
    for f in files:
        fn(f.read_bytes())


@pytest.mark.parametrize("name", sorted(af.TARGETS))
def test_short_coverage_guided_run_finds_no_crash(name):
    pytest.importorskip("atheris")
    r = af.run_target(name, seconds=3)
    assert not r["crashed"], r["log_tail"]
    assert r["executions"] and r["executions"] > 100 and r["cov"] and r["cov"] > 20, r


def test_saved_packet_corpus_is_the_current_format():
    """The packet seeds are af.packet_seeds() (rewrite them from it when the format changes):
    valid packets of this version, one of them deliberately tagged for the keyless lane."""
    saved = {f.name: f.read_bytes() for f in (CORPUS / "packet").iterdir()}
    assert saved == af.packet_seeds()
    outcomes: dict = {}
    fn = af.target("packet", outcomes=outcomes)
    for data in saved.values():
        fn(data)
    assert outcomes == {"accepted": 8, "unexpected_tag": 1, "wrong_side": 1}, outcomes


HEADER_REASONS = {"not_bytes", "short", "long", "bad_magic", "bad_version"}


def _mutated(corpus: list[bytes], n: int, seed: int):
    """libFuzzer-like mutations of the corpus: bit flips, byte sets, inserts, erases, and a
    new control byte."""
    rnd = random.Random(seed)
    for _ in range(n):
        b = bytearray(rnd.choice(corpus))
        for _ in range(rnd.randint(1, 4)):
            op = rnd.random()
            if op < 0.4:
                i = rnd.randrange(len(b) * 8)
                b[i >> 3] ^= 1 << (i & 7)
            elif op < 0.75:
                b[rnd.randrange(len(b))] = rnd.randrange(256)
            elif op < 0.85:
                b.insert(rnd.randint(0, len(b)), rnd.randrange(256))
            elif op < 0.95 and len(b) > 1:
                del b[rnd.randrange(len(b))]
            else:
                b[0] = rnd.randrange(256)
        yield bytes(b)


def test_packet_target_reaches_past_the_header_checks():
    """Mutations of the corpus get through the length, magic and version checks to the CRC,
    the side, the tag, the values and the link's own reasons, and some are accepted. (With the
    version-1 chunk sizes, the version-1 corpus and a fix() that left the CRC alone, a run like
    this ended at short, bad_magic and bad_version only.)"""
    outcomes: dict = {}
    fn = af.target("packet", outcomes=outcomes)
    for data in _mutated(list(af.packet_seeds().values()), 1500, seed=0):
        fn(data)
    total = sum(outcomes.values())
    past = {r: v for r, v in outcomes.items() if r not in HEADER_REASONS}
    assert sum(past.values()) > 0.6 * total, outcomes
    assert outcomes.get("accepted", 0) > 0.2 * total, outcomes
    for reason in ("bad_crc", "bad_side", "missing_tag", "unexpected_tag", "out_of_range", "wrong_side",
                   "from_future", "stale"):
        assert outcomes.get(reason, 0) > 0, (reason, outcomes)


def test_found_by_fuzzing_the_drag_force_is_bounded_whatever_the_command():
    """The first atheris run of the operator target: the drag spring's force had no bound
    (stiffness 1e300 gave inf N on the master's end effector)."""
    fn = af.target("operator")
    fn(b'{"mode": "drag", "target": [1e300, -1e300, 3], "stiffness_npm": 1e300, "damping_nspm": 1e300}')
    fn(b'{"mode": "drag", "target": [1, 2, 3], "stiffness_npm": 500}')


def test_parse_output_reads_libfuzzer_figures():
    text = ("#2\tINITED cov: 10 ft: 12 corp: 1/1b exec/s: 0 rss: 1Mb\n#500\tNEW    cov: 40 ft: 50 corp: 3/9b\n"
            "#1000\tDONE   cov: 45 ft: 61 corp: 4/12b lim: 4 exec/s: 100 rss: 100Mb\n"
            "stat::number_of_executed_units: 1000\nstat::average_exec_per_sec:     100\n")
    r = af.parse_output(text)
    assert (r["executions"], r["cov"], r["ft"], r["exec_per_s"], r["crashed"]) == (1000, 45, 61, 100, False)
    assert af.parse_output("==1== ERROR: libFuzzer: deadly signal")["crashed"]
