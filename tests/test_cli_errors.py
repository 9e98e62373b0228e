"""Invalid configuration fails at the start of every command: exit code 2, the field's
name and the reason on stderr, no traceback. The CLI runs as subprocesses (in parallel)."""
from __future__ import annotations

import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import pytest

from tests.proc_util import ROOT

COMMANDS = ("sim", "master", "netem", "demo")

# (--set override or extra args, field named in the message, words of the reason)
CASES = [
    (["--set", "network.m2s.delay_ms=-5"], "network.m2s.delay_ms", ">= 0"),
    (["--set", 'network.s2m="delay -3ms"'], "network.s2m", ">= 0"),
    (["--set", "sim.h_s=0"], "sim.h_s", "> 0"),
    (["--set", "sim.h_s=-0.001"], "sim.h_s", "> 0"),
    (["--set", "observer.p0_std=[0.0,0.05,0.04]"], "observer.p0_std", "> 0"),   # P0 = diag(p0_std^2) not PD
    (["--set", "observer.p0_std=[-1,0.05,0.04]"], "observer.p0_std", "> 0"),
    (["--set", "observer.p0_std=[1,2]"], "observer.p0_std", "3 entries"),
    (["--set", "sim.bogus_key=1"], "sim.bogus_key", "unknown key"),
    (["--set", "nosuchsection.x=1"], "nosuchsection", "unknown key"),
    (["--set", 'link.watchdog_timeout_ms="abc"'], "link.watchdog_timeout_ms", "must be a number"),
    (["--set", "link.seq_window=1.5"], "link.seq_window", "integer"),
    (["--set", "link.mode=3"], "link.mode", "must be one of"),
    (["--set", "link.watchdog_timeout_ms=-3"], "link.watchdog_timeout_ms", "> 0, got -3.0"),
    (["--set", "sim.h_s"], "sim.h_s", "section.key=value"),
    (["--set", 'network.m2s_timeline="[[step]]\nat_s=-1\n"'], "network.m2s_timeline.toml", "not valid TOML"),
    # TOML escapes in a basic string (a raw newline there is the syntax error above)
    (["--set", 'network.m2s_timeline="[[step]]\\nat_s=-1\\noutage_s=2\\n"'], "network.m2s_timeline.step[0].at_s",
     ">= 0, got -1.0"),
]


def _run(cmd: str, extra: list[str], env_extra: dict | None = None) -> subprocess.CompletedProcess:
    from common.runtime.auth import generate_key

    # a valid key: without one master and netem refuse to start before they check the rest
    env = dict(os.environ, PYTHONPATH=str(ROOT), BILATERAL_KEY=generate_key())
    env.update(env_extra or {})
    # --duration-s 1 and a free base port: if validation were missing, the command would
    # start and stop by itself (and the test would fail on the exit code)
    args = [sys.executable, "-m", "common.cli", cmd, *extra]
    if "--duration-s" not in extra:
        args += ["--duration-s", "1"]
    if cmd == "demo":
        args += ["--no-dashboard", "--base-port", "39411"]
    return subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)


def _check(cmd, extra, field, reason, env_extra=None):
    r = _run(cmd, extra, env_extra)
    where = f"{cmd} {extra}: rc {r.returncode}\n{r.stderr[-2000:]}"
    assert r.returncode == 2, where
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout, where
    assert f"bilateral {cmd}: error:" in r.stderr, where
    assert field in r.stderr and reason in r.stderr, where


@pytest.mark.parametrize("cmd", COMMANDS)
def test_invalid_fields_fail_at_start_with_name_and_reason(cmd):
    with ThreadPoolExecutor(4) as pool:
        futures = [pool.submit(_check, cmd, extra, field, reason) for extra, field, reason in CASES]
        errors = []
        for f in futures:
            try:
                f.result()
            except AssertionError as exc:
                errors.append(str(exc))
    assert not errors, "\n\n".join(errors)


@pytest.mark.parametrize("cmd", COMMANDS)
def test_a_key_on_the_command_line_is_refused(cmd):
    """--set realtime.key=... would be readable in /proc/PID/cmdline by every user: every
    command refuses it, saying where a key goes instead (sim and stress too: a sim --out would
    otherwise have carried it into its outputs)."""
    for value in ("short", '"a-long-enough-key-0123456789"'):
        _check(cmd, ["--set", f"realtime.key={value}"], "--set realtime.key", "key file")
        _check(cmd, ["--set", f"realtime={{key={value}}}" if value != "short" else "realtime.key="],
               "--set realtime.key", "BILATERAL_KEY")


@pytest.mark.parametrize("cmd", COMMANDS)
def test_bad_scenario_files(cmd, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[sim]\nh_s = -1\n")
    broken = tmp_path / "broken.toml"
    broken.write_text("[sim\nh_s = 1\n")
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("[link]\nwatchdog = 3\n")
    with ThreadPoolExecutor(4) as pool:
        for f in [pool.submit(_check, cmd, ["--scenario", str(bad)], "sim.h_s", "> 0"),
                  pool.submit(_check, cmd, ["--scenario", str(broken)], "broken.toml", "not valid TOML"),
                  pool.submit(_check, cmd, ["--scenario", str(unknown)], "link.watchdog", "unknown key"),
                  pool.submit(_check, cmd, ["--scenario", str(tmp_path / "missing.toml")], "scenario",
                              "neither a file"),
                  pool.submit(_check, cmd, [], "BILATERAL_KEY", "at least 16 bytes", {"BILATERAL_KEY": "short"})]:
            f.result()


@pytest.mark.parametrize("cmd,flag", [("sim", "--delay-ms"), ("netem", "--delay-ms"), ("demo", "--delay-ms"),
                                      ("stress", "--delay-ms"), ("demo", "--m2s"), ("stress", "--s2m"),
                                      ("master", "--duration-s"), ("demo", "--duration-s")])
def test_bad_flag_values(cmd, flag):
    r = _run(cmd, [flag, "-4"])
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert flag in r.stderr or "delay" in r.stderr, r.stderr
