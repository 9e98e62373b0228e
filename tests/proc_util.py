"""Helpers for integration tests: real processes on loopback, always cleaned up."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


class Procs:
    """Started processes; ``stop_all`` SIGINTs, waits, then SIGKILLs what is left."""

    def __init__(self, log_dir: Path):
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, args: list[str], prefix: list[str] | None = None) -> subprocess.Popen:
        log = open(self.log_dir / f"{name}.log", "ab")
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        p = subprocess.Popen((prefix or []) + [sys.executable, *args], cwd=ROOT, env=env,
                             stdout=log, stderr=subprocess.STDOUT)
        log.close()
        self.procs[name] = p
        return p

    def log(self, name: str) -> str:
        return (self.log_dir / f"{name}.log").read_text(errors="replace")

    def wait(self, name: str, timeout_s: float) -> int:
        return self.procs[name].wait(timeout_s)

    def kill(self, name: str, sig=signal.SIGKILL, timeout_s: float = 5.0) -> float:
        """Send ``sig`` and wait up to ``timeout_s`` for the exit, then SIGKILL; returns the
        seconds the process took to exit (or to be killed)."""
        p = self.procs[name]
        t0 = time.monotonic()
        if p.poll() is None:
            p.send_signal(sig)
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                p.send_signal(signal.SIGUSR1)  # its threads' stacks into its log (StopFlag)
                time.sleep(0.5)
                p.kill()
                p.wait(5)
        return time.monotonic() - t0

    def stop_all(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        t_end = time.monotonic() + 5
        for p in self.procs.values():
            try:
                p.wait(max(0.1, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)


def endpoints(ports: dict[str, int], name: str, host: str = "127.0.0.1") -> list[str]:
    args = ["--listen", f"tcp/{host}:{ports[name]}"]
    for other, port in ports.items():
        if other != name:
            args += ["--connect", f"tcp/{host}:{port}"]
    return args


def loopback_session_pair(prefix: str):
    """Two Zenoh peers on loopback, the first listening and the second dialling it, in a
    session of their own: (listener, dialler, Keys)."""
    from common.runtime.transport import (
        Keys,
        ZenohConfig,
        loopback_endpoint,
        open_session,
    )

    session = f"{prefix}{os.getpid()}"
    ep = loopback_endpoint()
    a = open_session(ZenohConfig(listen=(ep,), session=session))
    b = open_session(ZenohConfig(connect=(ep,), session=session))
    return a, b, Keys(session)
