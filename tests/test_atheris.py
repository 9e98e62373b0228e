"""Coverage-guided fuzzing (common.tools.atheris_fuzz): the saved corpus replays without a
crash, a short libFuzzer run per target finds none, and what fuzzing found stays fixed."""
from __future__ import annotations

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
