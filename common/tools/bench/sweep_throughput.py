"""Sweep throughput: lockstep runs per second on the local pool and on a Dask cluster of the stock
``dask scheduler`` + ``dask worker`` processes on loopback, the same cores and the same runs.

Measured in a fresh process (``python -m common.tools.bench.sweep_throughput OUT.json``), as
``bilateral stress`` runs: a pool forked from the bench's own process, after its other sections,
runs the same runs slower than one forked from a fresh process, which would make the cluster look
faster than the pool (see common/tools/bench/BENCHMARKS.md, "Runtime, transport and loops")."""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common.tools.bench.machine import ROOT, _child_env, log


def _jobs(n_runs: int, duration_s: float) -> list[dict]:
    """The quick grid's conditions with the default controller, over as many seeds as it takes."""
    from common.tools.stress.grid import load_grid
    from common.tools.stress.runner import make_jobs

    grid = load_grid("quick")
    grid.controllers = [c for c in grid.controllers if c.name == "default"]
    per_seed = len(grid.conditions)
    grid.spec.seeds = list(range(-(-n_runs // per_seed)))
    return make_jobs(grid, duration_s)[:n_runs]


def _timed(executor, jobs: list[dict], warmup: list[dict]) -> tuple[float, list[dict]]:
    from common.tools.stress.runner import run_jobs

    run_jobs(warmup, executor)  # imports and compiled kernels loaded in every worker
    t0 = time.perf_counter()
    rows = run_jobs(jobs, executor)
    return time.perf_counter() - t0, rows


def bench_executor(timeout_s: float = 900.0) -> dict:
    """:func:`measure` in a fresh child process; its result."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "executor.json"
        proc = subprocess.run([sys.executable, "-m", "common.tools.bench.sweep_throughput", str(out)], cwd=str(ROOT),
                              env=_child_env(), timeout=timeout_s)
        if proc.returncode != 0 or not out.exists():
            raise RuntimeError(f"the executor bench exited {proc.returncode}")
        return json.loads(out.read_text())


def measure(workers: int = 2, n_runs: int = 16, duration_s: float = 10.0, rounds: int = 3) -> dict:
    """Runs per second of the same ``n_runs`` lockstep runs, local pool and loopback cluster in turn
    (``rounds`` times each, interleaved, the best kept: on a shared machine the best round is the one
    least disturbed); the overhead is 1 - cluster / local. Runs last the quick grid's 10 s: the
    cluster's cost is per task (``cluster_cost_per_run_ms``), so shorter runs show more of it."""
    from common.tools.executor import DaskCluster, LocalPool, loopback_cluster
    from common.tools.stress.runner import TIMING_COLUMNS

    jobs = _jobs(n_runs, duration_s)
    warmup = jobs[:workers]
    log(f"executor: {len(jobs)} lockstep runs of {duration_s:g} s, {workers} local processes vs a loopback "
        f"Dask cluster of {workers} workers x 1 thread, {rounds} rounds each ...")
    walls: dict[str, list[float]] = {"local": [], "cluster": []}
    results = {}
    with loopback_cluster(workers, env=_child_env()) as (address, _), DaskCluster(address) as cluster:
        for _ in range(rounds):
            with LocalPool(workers) as pool:
                wall, results["local"] = _timed(pool, jobs, warmup)
            walls["local"].append(wall)
            wall, results["cluster"] = _timed(cluster, jobs, warmup)
            walls["cluster"].append(wall)

    def pure(rows):
        return json.dumps([{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows])

    local_rate = len(jobs) / min(walls["local"])
    cluster_rate = len(jobs) / min(walls["cluster"])
    out = {"runs": len(jobs), "duration_s": duration_s, "workers": workers, "rounds": rounds,
           "local_wall_s": walls["local"], "cluster_wall_s": walls["cluster"],
           "local_runs_per_s": local_rate, "cluster_runs_per_s": cluster_rate,
           "cluster_overhead": 1.0 - cluster_rate / local_rate,
           # what a task costs a worker on the cluster beyond the pool (ms, per run)
           "cluster_cost_per_run_ms": 1e3 * (min(walls["cluster"]) - min(walls["local"])) * workers / len(jobs),
           "identical_results": pure(results["local"]) == pure(results["cluster"])}
    log(f"  local {local_rate:.2f} runs/s, cluster {cluster_rate:.2f} runs/s: overhead "
        f"{100 * out['cluster_overhead']:.1f} % ({out['cluster_cost_per_run_ms']:.0f} ms per run); "
        f"results identical: {out['identical_results']}")
    return out


if __name__ == "__main__":
    Path(sys.argv[1]).write_text(json.dumps(measure()))
