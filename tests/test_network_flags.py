"""One set of network flags (--m2s, --s2m, --delay-ms) on sim, demo, netem and stress:
the same parser group, the same meaning (netem.network.NetworkFlags), clear errors."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from common.cli import build_parser
from common.errors import ConfigError
from common.scenario import load_scenario
from netem.network import NetworkFlags
from tests.proc_util import ROOT

COMMANDS = ("sim", "demo", "netem", "stress")


def _args(cmd: str, *argv: str):
    return build_parser([cmd]).parse_args([cmd, *argv])


@pytest.mark.parametrize("cmd", COMMANDS)
def test_every_network_command_takes_the_flags(cmd):
    args = _args(cmd, "--m2s", "loss 2% duplicate 1%", "--s2m", "loss 1%", "--delay-ms", "40",
                 "--set", "sim.seed=3")
    net = NetworkFlags.from_args(args).apply(load_scenario("paper").network)
    assert net.m2s.delay_ms == 40.0 and net.m2s.loss_pct == 2.0 and net.m2s.duplicate_pct == 1.0
    assert net.s2m.delay_ms == 40.0 and net.s2m.loss_pct == 1.0
    args = _args(cmd, "--m2s", "delay 120ms 10ms")
    net = NetworkFlags.from_args(args).apply(load_scenario("paper").network)
    assert (net.m2s.delay_ms, net.m2s.jitter_ms, net.s2m.delay_ms) == (120.0, 10.0, 300.0)


def test_from_args_refuses_delay_twice():
    with pytest.raises(ConfigError) as exc:
        NetworkFlags.from_args(_args("sim", "--m2s", "delay 120ms", "--delay-ms", "40"))
    assert exc.value.field == "--delay-ms" and "own delay" in exc.value.reason


def test_text_replaces_the_direction_whole_and_delay_keeps_the_rest():
    base = load_scenario("paper", ['network.m2s="delay 300ms 20ms loss 5%"']).network
    net = NetworkFlags(s2m="delay 50ms duplicate 1%").apply(base)
    assert net.s2m.delay_ms == 50.0 and net.s2m.duplicate_pct == 1.0 and net.m2s == base.m2s
    net = NetworkFlags(delay_ms=80.0).apply(base)
    assert (net.m2s.delay_ms, net.m2s.jitter_ms, net.m2s.loss_pct) == (80.0, 20.0, 5.0)
    assert net.s2m.delay_ms == 80.0
    assert NetworkFlags().apply(base) is base and not NetworkFlags()


@pytest.mark.parametrize("argv,field,words", [
    (["--m2s", "delya 3ms"], "--m2s netem", "unknown option"),
    (["--s2m", "delay 3xs"], "--s2m", "unknown time unit"),
    (["--delay-ms", "-1"], "--delay-ms", ">= 0"),
    (["--delay-ms", "nan"], "--delay-ms", ">= 0"),
    (["--m2s", "loss 1%", "--set", "network.m2s.loss_pct=2"], "--m2s", "use one of them"),
    (["--m2s", "loss 1%", "--set", 'network.m2s="delay 3ms"'], "--m2s", "use one of them"),
    (["--delay-ms", "5", "--set", "network.s2m.delay_ms=2"], "--delay-ms", "use one of them"),
    (["--delay-ms", "5", "--set", 'network.s2m="delay 2ms 1ms"'], "--delay-ms", "use one of them"),
    (["--delay-ms", "5", "--set", "network.s2m={jitter_ms=2}"], "--delay-ms", "use one of them"),
])
def test_bad_flags_name_the_flag(argv, field, words):
    with pytest.raises(ConfigError) as exc:
        NetworkFlags.from_args(_args("stress", *argv))
    assert exc.value.field.startswith(field) and words in str(exc.value), str(exc.value)


def test_flags_that_do_not_collide_with_set_are_fine():
    flags = NetworkFlags.from_args(_args("sim", "--delay-ms", "5", "--set", 'network.s2m="loss 2%"',
                                         "--set", "network.m2s.loss_pct=1", "--set", "network.seed=4"))
    sc = load_scenario("paper", ['network.s2m="loss 2%"', "network.m2s.loss_pct=1", "network.seed=4"])
    net = flags.apply(sc.network)
    assert (net.m2s.delay_ms, net.m2s.loss_pct, net.s2m.delay_ms, net.s2m.loss_pct) == (5.0, 1.0, 5.0, 2.0)


def test_argv_round_trips():
    flags = NetworkFlags(m2s="delay 10ms loss 1%", delay_ms=None, s2m="delay 20ms")
    assert NetworkFlags.from_args(_args("demo", *flags.argv())) == flags
    flags = NetworkFlags(delay_ms=12.5)
    assert NetworkFlags.from_args(_args("demo", *flags.argv())) == flags


def test_stress_jobs_carry_the_flags():
    from common.tools.stress.grid import load_grid
    from common.tools.stress.runner import build_scenario, make_jobs

    jobs = make_jobs(load_grid("quick"), 1.0, [], NetworkFlags(delay_ms=70.0))
    nets = [build_scenario(j).network for j in jobs[:4]]
    assert all(n.m2s.delay_ms == 70.0 and n.s2m.delay_ms == 70.0 for n in nets)
    # the conditions' other settings stay: the grid's second condition has 10 % loss
    assert any(n.m2s.loss_pct == 10.0 for n in nets)


def test_sim_runs_with_netem_text_from_the_command_line():
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "common.cli", "sim", "--m2s", "delay 300ms 10ms", "--s2m", "delay 120ms",
                        "--duration-s", "0.3"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "delay 300/120 ms" in r.stdout, r.stdout
