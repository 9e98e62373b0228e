"""Helpers for integration tests: real processes on loopback, always cleaned up."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def key_home(where: Path) -> dict:
    """The environment of a user whose config directory is ``where/xdg``, with a fresh default
    key there (``bilateral keygen`` with no argument): the processes started in it find the
    key as those started by hand do. ``BILATERAL_KEY`` of the test runner is left out."""
    from common.runtime.auth import default_key_path, write_key_file

    env = {k: v for k, v in os.environ.items() if k != "BILATERAL_KEY"}
    env["XDG_CONFIG_HOME"] = str(Path(where).resolve() / "xdg")
    path = default_key_path(env)
    if not path.exists():
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        write_key_file(path)
    return env


class Procs:
    """Started processes; ``stop_all`` SIGINTs, waits, then SIGKILLs what is left. They share
    one default key (``key_home``); ``env`` adds to their environment."""

    def __init__(self, log_dir: Path):
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}
        self.env = key_home(self.log_dir)

    def start(self, name: str, args: list[str], prefix: list[str] | None = None,
              env: dict | None = None) -> subprocess.Popen:
        log = open(self.log_dir / f"{name}.log", "ab")
        env = dict(self.env, PYTHONPATH=str(ROOT), **(env or {}))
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


def wait_until(cond, timeout_s: float = 10.0, step_s: float = 0.05) -> bool:
    """Poll ``cond()`` until it is true or ``timeout_s`` has passed; its last value."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(step_s)
    return bool(cond())
