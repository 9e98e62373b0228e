"""Closed loop in lockstep: the paper's two questions, the printed method failing,
and the default's targets on short runs (long runs: tests marked slow, and the
README's numbers from `bilateral sim --compare`)."""
import numpy as np
import pytest

from common.scenario import load_scenario
from common.tools.sim import simulate

# short version of the paper scenario: F_h for 6 s, then 6 s released
SHORT = ["sim.duration_s=12", "operator.release_s=6"]


def run(*overrides):
    return simulate(load_scenario("paper", SHORT + list(overrides)))


@pytest.fixture(scope="module")
def default_run():
    return run()


@pytest.fixture(scope="module")
def pd_run():
    return run("controller.kind=pd")


def test_slave_follows_master(default_run):
    """Question (1): when the master moves, the slave follows (delayed by T)."""
    m = default_run.metrics
    assert m["status"] == "ok"
    assert m["operator_displacement_max_m"] >= 0.10
    t = default_run.trace
    d = 300  # steps of T = 300 ms
    xm, xs = t["chi_m"][:-d, :2], t["chi_s"][d:, :2]
    moved = np.linalg.norm(xm - xm[0], axis=1)
    err = np.linalg.norm(xs - xm, axis=1)
    assert err.max() < 0.1 * moved.max()
    assert np.corrcoef(xm[:, 0], xs[:, 0])[0, 1] > 0.99


def test_error_vanishes_after_release(default_run):
    """Question (2): after F_h stops, the master-slave error vanishes."""
    m = default_run.metrics
    assert m["sync_error_after_release_max_m"] <= 1e-3
    sync = np.linalg.norm(default_run.trace["chi_m"][:, :2] - default_run.trace["chi_s"][:, :2], axis=1)
    assert sync[-500:].max() < 0.05 * sync.max()


def test_default_beats_pd(default_run, pd_run):
    m, p = default_run.metrics, pd_run.metrics
    assert p["status"] == "ok"
    assert m["delayed_tracking_rms_m"] <= 0.5 * p["delayed_tracking_rms_m"]
    assert m["chattering_index"] <= p["chattering_index"]
    assert m["growth_ratio"] <= 1.5


def test_estimation_claims(default_run):
    """Measured on this short run: position max 0.78 mm, disturbance RMS 0.54; a constant
    theta = 2.5 gives 112, 200x worse (the paper's claim: at least 10x)."""
    m = default_run.metrics
    assert m["position_estimation_error_max_m"] < 0.002
    assert m["disturbance_estimation_error_rms"] < 1.1
    constant = run("observer.form=constant", "sim.duration_s=6", "operator.release_s=3").metrics
    assert constant["disturbance_estimation_error_rms"] >= 10 * m["disturbance_estimation_error_rms"]


def test_paper_noise_2mm_stays_sound():
    m = run("sim.noise_std_m=0.002").metrics
    p = run("sim.noise_std_m=0.002", "controller.kind=pd").metrics
    assert m["status"] == "ok" and m["growth_ratio"] <= 1.5
    assert m["operator_displacement_max_m"] >= 0.10
    assert m["delayed_tracking_rms_m"] <= 0.5 * p["delayed_tracking_rms_m"]
    assert m["chattering_index"] <= p["chattering_index"]
    assert m["position_estimation_error_max_m"] < 0.016  # measured 7.8 mm
    assert m["disturbance_estimation_error_rms"] < 7.5  # measured 3.7


def test_printed_method_diverges():
    """The observer as printed, (I+theta) P, diverges within a second (common/ALGORITHM.md: 21 ms)."""
    m = simulate(load_scenario("printed", ["sim.duration_s=2"])).metrics
    assert m["status"] == "diverged"
    assert m["diverged_at_s"] < 1.0


def test_printed_observer_alone_diverges():
    m = run("observer.form=printed", "observer.allow_unstable=true", "sim.duration_s=2").metrics
    assert m["status"] == "diverged"


def test_lockstep_is_deterministic():
    a = run("sim.duration_s=1", "network.m2s.jitter_ms=5", "network.m2s.loss_pct=5").trace
    b = run("sim.duration_s=1", "network.m2s.jitter_ms=5", "network.m2s.loss_pct=5").trace
    np.testing.assert_array_equal(a["chi_s"], b["chi_s"])
    c = run("sim.duration_s=1", "network.m2s.jitter_ms=5", "network.m2s.loss_pct=5", "sim.seed=9").trace
    assert not np.array_equal(a["chi_s"], c["chi_s"])


@pytest.mark.slow
@pytest.mark.parametrize("noise", [0.0002, 0.002])
@pytest.mark.parametrize("delay_ms", [300, 500])
def test_default_stable_for_120_s(noise, delay_ms):
    m = simulate(load_scenario("paper", ["sim.duration_s=120", f"sim.noise_std_m={noise}",
                                         f"network.m2s.delay_ms={delay_ms}",
                                         f"network.s2m.delay_ms={delay_ms}"])).metrics
    assert m["status"] == "ok"
    assert m["growth_ratio"] <= 1.5


def test_sim_cli_writes_metrics_trace_and_plots(tmp_path):
    """`bilateral sim --out` writes metrics.json with the issue's keys, trace.npz and five PNGs."""
    import json

    from common.cli import main
    assert main(["sim", "--duration-s", "1", "--out", str(tmp_path)]) == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    for key in ("status", "diverged_at_s", "sync_error_rms_m", "sync_error_max_m",
                "sync_error_after_release_max_m", "delayed_tracking_rms_m", "position_estimation_error_max_m",
                "disturbance_estimation_error_rms", "chattering_index", "peak_force_n", "peak_torque_nm",
                "operator_displacement_max_m", "growth_ratio", "sim_time_s", "wall_time_s", "config"):
        assert key in m, key
    assert m["config"]["sim"]["duration_s"] == 1.0
    assert "chi_m" in np.load(tmp_path / "trace.npz").files
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert pngs == ["control_forces.png", "disturbance_estimation_error.png", "position_estimation_error.png",
                    "sliding_variables.png", "trajectories.png"]
    assert all((tmp_path / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)


def test_sim_cli_exit_status_says_whether_the_run_diverged():
    """A script can tell a diverged run from a stable one by the exit status alone."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from common.tools.sim_cli import EXIT_DIVERGED

    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    cmd = [sys.executable, "-m", "common.cli", "sim", "--duration-s", "0.5"]
    diverged = subprocess.run(cmd + ["--scenario", "printed"], env=env, capture_output=True, text=True,
                              timeout=120)
    assert diverged.returncode == EXIT_DIVERGED == 3, diverged.stderr
    assert "diverged" in diverged.stdout
    stable = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert stable.returncode == 0, stable.stderr
    assert "status                             ok" in stable.stdout
    help_text = subprocess.run(cmd + ["--help"], env=env, capture_output=True, text=True, timeout=60).stdout
    assert "3 the run diverged" in " ".join(help_text.split())


def test_sim_refuses_a_key_on_the_command_line_and_never_writes_one(tmp_path):
    """A key in a scenario file is a key the lockstep may use; metrics.json does not repeat it,
    and `--set realtime.key=...` is refused as every command refuses it (issue 28)."""
    from common.cli import main

    secret = "sim-test-key-7f3a9c2e5b1d8f4a"
    sc = tmp_path / "keyed.toml"
    sc.write_text(f'[sim]\nduration_s = 0.2\n[realtime]\nkey = "{secret}"\n')
    assert main(["sim", "--scenario", str(sc), "--out", str(tmp_path / "out"), "--no-plots"]) == 0
    assert secret not in (tmp_path / "out" / "metrics.json").read_text()
    assert main(["sim", "--set", f"realtime.key={secret}", "--duration-s", "0.2"]) == 2
