"""The run's metrics, one definition used everywhere (sim, stress, demo, bench).

Pure functions of a trace (dict of per-step arrays, SI units); see ALGORITHM.md
'Metrics'. Trace keys used: t_s (N,), chi_m, chi_s, chi_hat_m, chi_hat_s,
theta_hat_m, theta_hat_s, theta_true_m, theta_true_s, u_m, u_s, tau_m, tau_s (N, 3).
"""
from __future__ import annotations

import math

import numpy as np

RELEASE_WINDOW_S = 5.0     # sync error "after release": the last 5 s after F_h stops
ESTIMATION_SKIP_S = 1.0    # estimation errors are scored after the first second


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a)))) if a.size else math.nan


def _max(a: np.ndarray) -> float:
    return float(np.max(a)) if a.size else math.nan


def divergence(trace: dict, force_bound_n: float) -> tuple[str, float | None]:
    """('diverged', t) at the first non-finite state or |u| above the bound, else ('ok', None).
    |u| is what the law asked for before the actuator limits (``u_demand_*``) where the
    trace has it (the applied u never exceeds the limits)."""
    t = trace["t_s"]
    bad = np.zeros(len(t), dtype=bool)
    for key in ("u_m", "u_s", "chi_m", "chi_s"):
        a = trace[key]
        bad |= ~np.all(np.isfinite(a), axis=1)
    for key in ("u_m", "u_s"):
        with np.errstate(invalid="ignore"):
            demand = trace.get(key.replace("u_", "u_demand_"))
            a = np.max(np.abs(trace[key]), axis=1) if demand is None else demand
            bad |= np.nan_to_num(a, nan=np.inf) > force_bound_n
    if bad.any():
        return "diverged", float(t[np.argmax(bad)])
    return "ok", None


def growth_ratio(u: np.ndarray) -> float:
    """RMS u over the last 20 % of the run / RMS u over 5 % to 25 %."""
    n = len(u)
    early = u[int(0.05 * n):int(0.25 * n)]
    late = u[int(0.8 * n):]
    den = _rms(early)
    return _rms(late) / den if den > 0 else math.nan


def chattering_index(u: np.ndarray) -> float:
    """Mean over steps of |u(j+1) - u(j)| (N per step)."""
    if len(u) < 2:
        return math.nan
    return float(np.mean(np.linalg.norm(np.diff(u, axis=0), axis=1)))


def compute(trace: dict, h_s: float, delay_m2s_s: float, release_s: float,
            force_bound_n: float = 1e5) -> dict:
    """All metrics of a run. ``delay_m2s_s`` is the nominal master->slave delay T_m
    used by the delayed tracking error; ``release_s`` is when F_h stops."""
    t = trace["t_s"]
    n = len(t)
    status, t_div = divergence(trace, force_bound_n)
    if status == "diverged":  # score the part before divergence
        n = max(int(np.searchsorted(t, t_div)), 1)
    cut = {k: v[:n] for k, v in trace.items()}
    t = cut["t_s"]
    pm, ps = cut["chi_m"][:, :2], cut["chi_s"][:, :2]
    sync = np.linalg.norm(pm - ps, axis=1)
    d = int(round(delay_m2s_s / h_s))
    track = np.linalg.norm(ps[d:] - pm[:n - d], axis=1) if n > d else np.array([])
    end = t[-1] if n else 0.0
    after = sync[t >= max(release_s, end - RELEASE_WINDOW_S)] if end > release_s else np.array([])
    est = t >= ESTIMATION_SKIP_S
    pos_err = np.concatenate([
        np.linalg.norm(cut["chi_m"][est, :2] - cut["chi_hat_m"][est, :2], axis=1),
        np.linalg.norm(cut["chi_s"][est, :2] - cut["chi_hat_s"][est, :2], axis=1)])
    dist_err = np.concatenate([(cut["theta_hat_m"] - cut["theta_true_m"])[est],
                               (cut["theta_hat_s"] - cut["theta_true_s"])[est]])
    u_both = np.concatenate([cut["u_m"], cut["u_s"]], axis=1)
    return {
        "status": status,
        "diverged_at_s": t_div,
        "sync_error_rms_m": _rms(sync),
        "sync_error_max_m": _max(sync),
        "sync_error_after_release_max_m": _max(after),
        "delayed_tracking_rms_m": _rms(track),
        "position_estimation_error_max_m": _max(pos_err),
        "disturbance_estimation_error_rms": _rms(dist_err),
        "chattering_index": 0.5 * (chattering_index(cut["u_m"]) + chattering_index(cut["u_s"])),
        "peak_force_n": _max(np.linalg.norm(u_both.reshape(n, 2, 3)[:, :, :2], axis=2)),
        "peak_torque_nm": _max(np.abs(np.concatenate([cut["tau_m"], cut["tau_s"]], axis=1))),
        "operator_displacement_max_m": _max(np.linalg.norm(pm - pm[0], axis=1)),
        "growth_ratio": growth_ratio(u_both),
        "sim_time_s": float(t[-1] + h_s) if n else 0.0,
    }
