"""The machine a bench ran on, its log line, and helpers for child processes and ports."""
from __future__ import annotations

import os
import platform
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]


def machine_info() -> dict:
    import numpy as np

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        import dartpy
        dart_version = getattr(dartpy, "__version__", None)
        if dart_version is None:
            from importlib.metadata import version
            dart_version = version("dartpy")
    except Exception:
        dart_version = "unknown"
    try:
        from importlib.metadata import version
        zenoh_version = version("eclipse-zenoh")
    except Exception:
        zenoh_version = "unknown"
    try:
        import numba
        numba_version = f"{numba.__version__}" + ("" if not numba.config.DISABLE_JIT else " (JIT disabled)")
    except Exception:
        numba_version = "unknown"
    from common.runtime.transport import ZENOH_RUNTIME_DEFAULT, ZENOH_RUNTIME_ENV

    try:
        load = list(os.getloadavg())
    except OSError:
        load = [float("nan")] * 3
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "dartpy": dart_version,
        "zenoh": zenoh_version,
        # the children's zenoh threads (common.runtime.transport.import_zenoh)
        "zenoh_runtime": os.environ.get(ZENOH_RUNTIME_ENV, ZENOH_RUNTIME_DEFAULT),
        "numba": numba_version,
        "kernel": platform.release(),
        "loadavg_start": load,
        "root": hasattr(os, "geteuid") and os.geteuid() == 0,
    }


def log(text: str) -> None:
    print(f"bilateral bench: {text}", flush=True)


def _child_env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env
