"""common.tools.executor: outcomes, failing tasks and lost workers on the local pool and on a real
Dask cluster (the stock ``dask scheduler`` + ``dask worker`` on loopback), and the stress grid and
``sim --compare`` giving the same results on both."""
from __future__ import annotations

import json
import os
import tomllib
from pathlib import Path

import pytest

from common.errors import UserError
from common.tools import executor as ex
from tests.proc_util import ROOT


def halve(x: float) -> float:
    if x < 0:
        raise ValueError(f"negative: {x}")
    return x / 2


def die_once(item: tuple[str, int]) -> int:
    """Kills its own worker process on the first attempt (a marker file remembers it)."""
    marker, x = item
    if x == 1 and not os.path.exists(marker):
        Path(marker).touch()
        os._exit(3)
    return x * 10


def always_die(x: int) -> int:
    os._exit(4)


@pytest.mark.parametrize("jobs", [1, 2])
def test_local_pool_yields_every_outcome_and_a_raise_is_an_outcome(jobs):
    with ex.LocalPool(jobs) as pool:
        got = sorted(pool.map(halve, [4.0, -1.0, 3.0]), key=lambda o: o.index)
    assert [o.index for o in got] == [0, 1, 2]
    assert [o.value for o in got] == [2.0, None, 1.5] and got[0].ok and not got[1].ok
    assert got[1].error.startswith("ValueError: negative: -1.0 (at test_executor.py:")


def test_local_pool_reruns_the_tasks_of_a_dead_worker(tmp_path):
    with ex.LocalPool(2, retries=1) as pool:
        got = {o.index: o for o in pool.map(die_once, [(str(tmp_path / "m"), x) for x in range(4)])}
    assert (tmp_path / "m").exists()  # the worker did die once
    assert [got[i].value for i in range(4)] == [0, 10, 20, 30]
    with ex.LocalPool(2, retries=1) as pool:
        lost = list(pool.map(always_die, [1]))
    assert len(lost) == 1 and lost[0].error == "worker process died (2 attempts)"


def test_bad_executor_options_are_user_errors():
    with pytest.raises(UserError, match="--jobs must be >= 1"):
        ex.LocalPool(0)
    with pytest.raises(UserError, match="tcp://HOST:PORT"):
        ex.make_executor("127.0.0.1:8786", 2)
    with pytest.raises(UserError, match="cannot connect"):
        with ex.DaskCluster(f"tcp://127.0.0.1:{ex.free_port()}", connect_timeout_s=1):
            pass


# ---- a real cluster on loopback ---------------------------------------------
GRID = """
duration_s = 1.0
release_s = 0.5
seeds = [0, 1]
controllers = ["default"]
[network]
delay_ms = [100.0]
jitter_ms = [20.0]
loss_pct = [0.0, 10.0]
"""


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    env = dict(os.environ, PYTHONPATH=str(ROOT))  # the workers import this checkout
    with ex.loopback_cluster(2, env=env, log_dir=tmp_path_factory.mktemp("dask")) as (address, _):
        yield address


def _pure(rows: list[dict]) -> str:
    """The rows without their timings, floats by repr (NaN equals NaN here, unlike in ==)."""
    from common.tools.stress.runner import TIMING_COLUMNS

    return json.dumps([{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows])


@pytest.mark.integration
def test_cluster_gives_the_local_pools_results_bit_for_bit(cluster):
    from common.tools.stress.grid import parse_grid
    from common.tools.stress.runner import make_jobs, run_jobs

    grid = parse_grid(tomllib.loads(GRID), "small")
    jobs = make_jobs(grid)
    assert len(jobs) == 4
    with ex.LocalPool(2) as pool:
        local = run_jobs(jobs, pool)
    with ex.DaskCluster(cluster) as dask:
        assert "2 workers" in dask.description
        remote = run_jobs(jobs, dask)
    assert all(r["status"] == "ok" for r in local)
    assert len({r["sync_error_rms_m"] for r in local}) == 4  # the seeds and the loss do matter
    assert _pure(remote) == _pure(local)  # every float's repr: bit for bit


@pytest.mark.integration
def test_cluster_reruns_a_lost_workers_task_and_reports_a_raise(cluster, tmp_path):
    with ex.DaskCluster(cluster, retries=1) as dask:
        got = {o.index: o for o in dask.map(die_once, [(str(tmp_path / "m"), x) for x in range(3)])}
        bad = list(dask.map(halve, [-2.0]))
    assert (tmp_path / "m").exists()
    assert [got[i].value for i in range(3)] == [0, 10, 20]
    assert bad[0].error.startswith("ValueError: negative: -2.0")


@pytest.mark.integration
def test_cluster_with_other_code_is_refused(cluster, monkeypatch):
    monkeypatch.setattr(ex.DaskCluster, "_local_fingerprint", lambda self: "not this code")
    with pytest.raises(UserError, match=r"\d of \d workers run other bilateral code"):
        with ex.DaskCluster(cluster):
            pass


def test_code_fingerprint_changes_with_a_source_file(tmp_path):
    for pkg in ex.PACKAGES:
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    before = ex.code_fingerprint(tmp_path)
    (tmp_path / "netem" / "core.py").write_text("X = 1\n")
    assert ex.code_fingerprint(tmp_path) != before
    assert ex.code_fingerprint() == ex.code_fingerprint()


@pytest.mark.integration
def test_compare_on_the_cluster_equals_local(cluster, monkeypatch, capsys):
    import argparse

    from common.tools import sim_cli

    from common.kinds import Variant

    rows = [Variant("default", "default (sound)"), Variant("pd", "PD baseline", ("controller.kind=pd",)),
            Variant("broken", "broken", ("observer.form=nope",))]
    monkeypatch.setattr(sim_cli, "compare_variants", lambda contact, keys=None: rows)
    p = argparse.ArgumentParser()
    sim_cli.add_arguments(p)
    tables = []
    for extra in (["--jobs", "2"], ["--scheduler", cluster]):
        assert sim_cli.run(p.parse_args(["--compare", "--compare-delays-ms", "300", "--duration-s", "0.5",
                                         *extra])) == 0
        tables.append(capsys.readouterr().out)
    assert tables[0] == tables[1]
    rows = [line for line in tables[0].splitlines() if line.startswith("| ") and "---" not in line][1:]
    assert [r.split(" | ")[0] for r in rows] == ["| default (sound)", "| PD baseline", "| broken"]
    assert "| ok |" in rows[0] and "error: ConfigError" in rows[2]
