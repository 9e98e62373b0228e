"""Real-time priority by default where permitted: the sides and the relay ask for SCHED_FIFO
and lock their memory; each prints one line saying what it got; an unprivileged process gets
normal scheduling and the same line, not an error; --no-realtime-priority opts out."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest

from common.runtime.loop import RealtimeConfig, scheduling_line
from common.runtime.transport import free_tcp_port
from tests.proc_util import ROOT

DENIED = (False, "SCHED_FIFO not permitted (EPERM): run as root, or grant CAP_SYS_NICE or an rtprio limit "
                 "(ulimit -r); continuing with normal scheduling")


def test_priority_is_the_default():
    assert RealtimeConfig().realtime_priority is True


def test_scheduling_line_says_what_was_obtained():
    assert scheduling_line(True, (True, "SCHED_FIFO priority 50"), (False, "not requested"),
                           (True, "memory locked")) == "SCHED_FIFO priority 50; memory locked"
    line = scheduling_line(True, DENIED, (True, "normal scheduling, 100 us fair slice"),
                           (False, "memory not locked (EPERM: needs CAP_IPC_LOCK or ulimit -l)"))
    assert line.startswith("normal scheduling, 100 us fair slice (SCHED_FIFO not permitted (EPERM)")
    assert "continuing" not in line and line.endswith("memory not locked (EPERM: needs CAP_IPC_LOCK or ulimit -l)")
    off = scheduling_line(False, (False, "not requested"), (False, "not requested"), (False, ""))
    assert off == "normal scheduling (real-time priority off (--no-realtime-priority)); memory not locked"


def _run(cmd: list[str], prefix: list[str] | None = None) -> subprocess.CompletedProcess:
    from common.runtime.auth import generate_key

    env = dict(os.environ, PYTHONPATH=str(ROOT), BILATERAL_KEY=generate_key())
    port = free_tcp_port()
    argv = [sys.executable, "-m", *cmd, "--listen", f"tcp/127.0.0.1:{port}", "--duration-s", "1",
            "--set", "realtime.use_netem=false"]
    if prefix:   # capsh -- -c "COMMAND": one shell word
        import shlex
        argv = prefix + [" ".join(shlex.quote(a) for a in argv)]
    return subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)


def _lines(r: subprocess.CompletedProcess) -> list[str]:
    return [ln for ln in (r.stdout + r.stderr).splitlines() if "scheduling:" in ln]


@pytest.mark.integration
@pytest.mark.parametrize("module", ["master", "netem"])
def test_one_line_with_what_the_process_got(module):
    r = _run([module])
    assert r.returncode == 0, r.stderr
    lines = _lines(r)
    assert len(lines) == 1, r.stdout + r.stderr
    if os.geteuid() == 0:
        assert lines[0].endswith("scheduling: SCHED_FIFO priority 50; memory locked"), lines
    else:
        assert "normal scheduling" in lines[0], lines
    off = _run([module, "--no-realtime-priority"])
    assert off.returncode == 0 and len(_lines(off)) == 1, off.stderr
    assert "real-time priority off (--no-realtime-priority)" in _lines(off)[0]


@pytest.mark.integration
@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("capsh") is None, reason="needs root and capsh")
@pytest.mark.parametrize("module", ["slave", "netem"])
def test_unprivileged_process_runs_with_normal_scheduling(module):
    # root without CAP_SYS_NICE and CAP_IPC_LOCK (and RLIMIT_RTPRIO 0): as an ordinary user
    r = _run([module], ["capsh", "--drop=cap_sys_nice,cap_ipc_lock", "--", "-c"])
    assert r.returncode == 0, r.stdout + r.stderr
    lines = _lines(r)
    assert len(lines) == 1 and "normal scheduling" in lines[0] and "SCHED_FIFO not permitted" in lines[0], lines
    assert "memory not locked" in lines[0] and "Traceback" not in r.stderr
    assert not any("scheduling:" in ln for ln in r.stderr.splitlines()), "an error stream line"
