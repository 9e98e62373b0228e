"""The run's metrics, one definition used everywhere (sim, stress, demo, bench).

Pure functions of a trace (dict of per-step arrays, SI units); see common/ALGORITHM.md
'Metrics'. Trace keys used: t_s (N,), chi_m, chi_s, chi_hat_m, chi_hat_s,
theta_hat_m, theta_hat_s, theta_true_m, theta_true_s, u_m, u_s, tau_m, tau_s (N, 3).
"""
from __future__ import annotations

import math

import numpy as np

from common.kinds import ENVIRONMENTS

RELEASE_WINDOW_S = 5.0     # sync error "after release": the last 5 s after F_h stops
ESTIMATION_SKIP_S = 1.0    # estimation errors are scored after the first second


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a)))) if a.size else math.nan


def _max(a: np.ndarray) -> float:
    return float(np.max(a)) if a.size else math.nan


def divergence(trace: dict, force_bound_n: float) -> tuple[str, float | None]:
    """('diverged', t) at the first non-finite state or |u| above the bound, else ('ok', None).
    |u| is what the law asked for before the actuator limits (``u_demand_*``) where the
    trace has it (the applied u never exceeds the limits).

    Parameters
    ----------
    trace : dict of ndarray
        The run's trace: ``t_s`` (N,), ``u_m``, ``u_s``, ``chi_m``, ``chi_s`` (N, 3) and,
        where present, ``u_demand_m``, ``u_demand_s`` (N,).
    force_bound_n : float
        Largest |u| component (N, or N m on the orientation axis) of a run that has not
        diverged.

    Returns
    -------
    status : str
        ``'diverged'`` or ``'ok'``.
    t_s : float or None
        Time of the first bad step (s), None when ``'ok'``.
    """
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
    """RMS u over the last 20 % of the run / RMS u over 5 % to 25 %.

    Parameters
    ----------
    u : ndarray, shape (N, k)
        Control effort per step (any unit: the ratio has none).

    Returns
    -------
    float
        The ratio; NaN when the early window's RMS is 0 or empty.
    """
    n = len(u)
    early = u[int(0.05 * n):int(0.25 * n)]
    late = u[int(0.8 * n):]
    den = _rms(early)
    return _rms(late) / den if den > 0 else math.nan


def chattering_index(u: np.ndarray) -> float:
    """Mean over steps of |u(j+1) - u(j)| (N per step).

    Parameters
    ----------
    u : ndarray, shape (N, 3)
        Control effort per step (N).

    Returns
    -------
    float
        The mean norm of the step-to-step change (N); NaN for fewer than 2 steps.
    """
    if len(u) < 2:
        return math.nan
    return float(np.mean(np.linalg.norm(np.diff(u, axis=0), axis=1)))


def compute(trace: dict, h_s: float, delay_m2s_s: float, release_s: float,
            force_bound_n: float = 1e5) -> dict:
    """All metrics of a run. ``delay_m2s_s`` is the nominal master->slave delay T_m
    used by the delayed tracking error; ``release_s`` is when F_h stops.

    A diverged run is scored up to its divergence.

    Parameters
    ----------
    trace : dict of ndarray
        The run's trace (see the module docstring for the keys): ``t_s`` (N,) in s, the
        others (N, 3) in SI units.
    h_s : float
        Sampling period h (s).
    delay_m2s_s : float
        Nominal master->slave delay T_m (s).
    release_s : float
        When the operator's force F_h stops (s).
    force_bound_n : float, optional
        |u| (N) above which the run counts as diverged (see :func:`divergence`).

    Returns
    -------
    dict
        Metric name -> value, units in the names: ``status``, ``diverged_at_s``,
        ``sync_error_rms_m``, ``sync_error_max_m``, ``sync_error_after_release_max_m``,
        ``delayed_tracking_rms_m``, ``position_estimation_error_max_m``,
        ``disturbance_estimation_error_rms``, ``chattering_index`` (N per step),
        ``peak_force_n``, ``peak_torque_nm``, ``operator_displacement_max_m``,
        ``growth_ratio``, ``sim_time_s``. NaN where a window is empty.
    """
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


# -- contact (README 'Contact and force feedback') ---------------------------------
STEADY_CONTACT_S = 0.5     # steady contact: the slave in contact for the last 0.5 s ...
STEADY_SPEED_MPS = 0.01    # ... and the master slower than 1 cm/s
HOLD_MIN_S = 1.0           # a hold: a run of steady-contact samples at least this long
PUSHING_N = 0.5            # the operator still pushes: F_h . n above this
SPEED_WINDOW_S = 0.1       # the master's speed: mean over this window
ENTRY_DEPTH_M = 0.002      # an entry made at speed: the master goes at least 2 mm in
ENTRY_SPEED_WINDOW_S = 0.02  # the entry speed: mean normal speed over the entry's first 20 ms
RATE_WINDOW_S = 0.01       # the felt force's rate: differences over 10 ms
HOLD_SETTLE_S = 1.0        # hold motion: from 1 s after the operator's input stops changing ...
HOLD_WINDOW_MIN_S = 2.0    # ... in stretches at least this long
HOLD_MOTION_LIMIT_M = 0.005  # more master motion than this while the hand holds still: a limit cycle


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) of the runs of True in ``mask``."""
    if not mask.size:
        return []
    d = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def contact_metrics(trace: dict, h_s: float, normal, point, release_s: float) -> dict:
    """Contact metrics of a run against the wall n . (p - p0) > 0 (``normal`` unit, ``point`` p0).

    Trace keys: t_s, chi_m, chi_s, chi_dot_m, f_h_m (F_h on the master), force_ext_s (F_e on
    the slave, pointing out of the wall); optional channel energies ``energy_*_j`` (J).
    Steady contact: the slave in contact for the last STEADY_CONTACT_S, the master slower than
    STEADY_SPEED_MPS (mean over SPEED_WINDOW_S), the operator pushing.
    - static stiffness: median(F_h . n) / median(master depth) over steady contact (N/m; inf
      when the master stays outside while pushing): a ratio at rest, not what pressing in
      feels like (that is ``hand_metrics``' loading stiffness);
    - force tracking error: median |F_h.n + F_e.n| / |F_e.n| over steady contact;
    - ripple: std(F_e.n) / |mean(F_e.n)| per hold, the worst hold;
    - contact losses: the slave leaving the wall after a hold (STEADY_CONTACT_S in contact)
      while the operator still pushes (F_h . n > PUSHING_N) with the master still inside (a
      withdrawal is not a loss), and the master leaving it after a hold while the operator
      still pushes; impact bounces: contacts shorter than STEADY_CONTACT_S;
    - what the hand feels (``hand_metrics``): operator-port energy, loading stiffness,
      rate-hardness, force onset latency, overshoot, hold motion;
    - slave penetration: max depth; drift after release: max master-slave offset (x, y)
      over the last RELEASE_WINDOW_S after release_s;
    - channel energy: the minimum over the run of each ``energy_*`` trace (J).

    Parameters
    ----------
    trace : dict of ndarray
        The run's trace: ``t_s`` (N,) in s; ``chi_m``, ``chi_s`` (m), ``chi_dot_m`` (m/s),
        ``f_h_m``, ``force_ext_s`` (N), each (N, 3); optional ``energy_*`` (N,) in J.
    h_s : float
        Sampling period h (s).
    normal : sequence of float
        The wall's unit normal n (x, y), pointing into the wall.
    point : sequence of float
        A point p0 (x, y) on the wall surface (m).
    release_s : float
        When the operator's force F_h stops (s).

    Returns
    -------
    dict
        Metric name -> value: ``steady_contact_s``, ``static_stiffness_npm`` (N/m),
        ``force_tracking_error``, ``operator_force_n``, ``master_depth_m``, ``ripple``,
        ``holds``, ``contact_losses``, ``impact_bounces``, ``contacts``,
        ``slave_penetration_max_m``, ``master_penetration_max_m``,
        ``drift_after_release_m``, ``<energy key>_min`` (J) and ``hand_metrics``'. NaN where
        undefined.
    """
    n = np.asarray(normal, dtype=float)[:2]
    p0 = np.asarray(point, dtype=float)[:2]
    t = trace["t_s"]
    cm, cs = trace["chi_m"][:, :2], trace["chi_s"][:, :2]
    dm, ds = (cm - p0) @ n, (cs - p0) @ n
    fh = trace["f_h_m"][:, :2] @ n
    fe = trace["force_ext_s"][:, :2] @ n
    # master speed over the last 0.1 s (position difference: the arm's vibration averages out)
    lag = max(int(round(SPEED_WINDOW_S / h_s)), 1)
    vm = np.full(len(t), np.inf)
    if len(t) > lag:
        vm[lag:] = np.linalg.norm(cm[lag:] - cm[:-lag], axis=1) / (lag * h_s)
    inside = ds > 0
    k = max(int(round(STEADY_CONTACT_S / h_s)), 1)
    # in contact for the last k samples: a running count of consecutive contact samples
    run = np.zeros(len(t), dtype=np.int64)
    for a, b in _runs(inside):
        run[a:b] = np.arange(1, b - a + 1)
    steady = (run >= k) & (vm < STEADY_SPEED_MPS) & (fh > PUSHING_N)
    out: dict = {"steady_contact_s": float(steady.sum() * h_s)}
    if steady.any():
        depth_m, f_op = float(np.median(dm[steady])), float(np.median(fh[steady]))
        out["static_stiffness_npm"] = f_op / depth_m if depth_m > 0 else math.inf
        with np.errstate(divide="ignore", invalid="ignore"):
            err = np.abs(fh[steady] + fe[steady]) / np.abs(fe[steady])
        out["force_tracking_error"] = float(np.median(err))
        out["operator_force_n"] = f_op
        out["master_depth_m"] = depth_m
    else:
        out.update(static_stiffness_npm=math.nan, force_tracking_error=math.nan, operator_force_n=math.nan,
                   master_depth_m=math.nan)
    ripples = [float(np.std(fe[a:b]) / abs(np.mean(fe[a:b]))) for a, b in _runs(steady)
               if (b - a) * h_s >= HOLD_MIN_S and np.mean(fe[a:b]) != 0]
    out["ripple"] = max(ripples) if ripples else math.nan
    out["holds"] = len(ripples)
    # a loss: leaving after at least STEADY_CONTACT_S in contact (a hold) while still pushed in;
    # a bounce: a contact shorter than that (the impact)
    losses = bounces = 0
    for a, b in _runs(inside):
        if b >= len(t):
            continue
        if b - a < k:
            bounces += 1
        elif fh[b] > PUSHING_N and dm[b] > 0:
            losses += 1
    out["slave_contact_losses"] = out["contact_losses"] = losses
    out["impact_bounces"] = bounces
    out["contacts"] = len(_runs(inside))
    out["slave_penetration_max_m"] = float(ds.max()) if ds.size else math.nan
    out["master_penetration_max_m"] = float(dm.max()) if dm.size else math.nan
    end = t[-1] if len(t) else 0.0
    after = t >= max(release_s, end - RELEASE_WINDOW_S)
    out["drift_after_release_m"] = (_max(np.linalg.norm(cm[after] - cs[after], axis=1))
                                    if end > release_s else math.nan)
    for key in sorted(k for k in trace if k.startswith("energy_")):
        e = trace[key]
        ok = np.isfinite(e)
        out[f"{key}_min"] = float(np.min(e[ok])) if ok.any() else math.nan
    out.update(hand_metrics(trace, h_s, n, p0, steady, k))
    out["contact_losses"] += out["master_contact_losses"]
    return out


def operator_energy(trace: dict, h_s: float) -> np.ndarray:
    """E_op(t) = integral of F_h . v_m dt (J): the energy the operator put into the master (> 0)
    or took out of it (< 0). A passive teleoperator with a passive environment never gives the
    hand more than it stored at the start: min E_op >= -E(0).

    Parameters
    ----------
    trace : dict of ndarray
        ``f_h_m`` (N, N, N m) and ``chi_dot_m`` (m/s, m/s, rad/s), each (N, 3).
    h_s : float
        Sampling period h (s).

    Returns
    -------
    ndarray, shape (N,)
        E_op after each step (J).
    """
    return np.cumsum(np.sum(trace["f_h_m"] * trace["chi_dot_m"], axis=1)) * h_s


def hand_metrics(trace: dict, h_s: float, normal, point, steady=None, k_steady: int | None = None) -> dict:
    """What the operator's hand feels of a wall (CONTACT.md's metrics), per entry of the master.

    An entry is a run of the master inside the wall plane (master depth d_m = n . (x_m - p0) > 0)
    that goes at least ENTRY_DEPTH_M in. Per entry: the loading stiffness (least-squares slope of
    F_h . n against d_m from the entry to its deepest point); the force onset latency (from the
    crossing to F_h . n reaching half its hold value: the median over the entry's steady contact,
    else its largest); the rate-hardness (the largest rate of F_h . n over RATE_WINDOW_S up to the
    onset, over the entry speed; a spring wall of stiffness K gives K); the overshoot (the deepest
    d_m before the first steady contact of the entry, all of it without one).

    Parameters
    ----------
    trace : dict of ndarray
        ``t_s``, ``chi_m`` (m), ``chi_dot_m`` (m/s), ``f_h_m`` (N), each (N, 3) but ``t_s`` (N,);
        optional ``operator_holding_m`` (N,) bool: the operator's own input is still (the hand
        holds its position, the push its force); without it hold motion is NaN.
    h_s : float
        Sampling period h (s).
    normal, point : sequence of float
        The wall's unit normal n (into the wall) and a point p0 of it (x, y; m).
    steady : ndarray of bool, optional
        Steady contact per step (``contact_metrics``); none without it.
    k_steady : int, optional
        Steps in contact before a hold counts (losses of the master after it).

    Returns
    -------
    dict
        ``operator_energy_min_j`` (the minimum of E_op including its start, 0), ``operator_energy_end_j``
        (J); ``loading_stiffness_npm`` (median over entries), ``rate_hardness_npm`` (the
        smallest), ``force_onset_latency_s`` (the longest), ``overshoot_m`` (the largest), each
        also per entry as ``*_per_entry``; ``entries``; ``hold_motion_pp_m`` (the largest
        peak-to-peak d_m over the stretches where the operator holds still, from HOLD_SETTLE_S
        into each, stretches of at least HOLD_WINDOW_MIN_S; m); ``limit_cycle`` (hold motion
        above HOLD_MOTION_LIMIT_M); ``master_contact_losses`` (the master leaving the wall after
        a hold while the operator still pushes).
    """
    n = np.asarray(normal, dtype=float)[:2]
    p0 = np.asarray(point, dtype=float)[:2]
    N = len(trace["t_s"])
    dm = (trace["chi_m"][:, :2] - p0) @ n
    vn = trace["chi_dot_m"][:, :2] @ n
    fh = trace["f_h_m"][:, :2] @ n
    steady = np.zeros(N, dtype=bool) if steady is None else steady
    e_op = operator_energy(trace, h_s)
    out: dict = {"operator_energy_min_j": float(min(0.0, e_op.min())) if N else math.nan,
                 "operator_energy_end_j": float(e_op[-1]) if N else math.nan}
    w_speed = max(int(round(ENTRY_SPEED_WINDOW_S / h_s)), 1)
    w_rate = max(int(round(RATE_WINDOW_S / h_s)), 1)
    k_load, hardness, onset, overshoot = [], [], [], []
    losses = 0
    k_steady = k_steady or max(int(round(STEADY_CONTACT_S / h_s)), 1)
    for a, b in _runs(dm > 0):
        if b < N and b - a >= k_steady and fh[b] > PUSHING_N:
            losses += 1  # pushed out of the wall while the hand still pushes in
        deep = a + int(np.argmax(dm[a:b]))
        if dm[deep] < ENTRY_DEPTH_M:
            continue
        first_steady = np.flatnonzero(steady[a:b])
        settle = a + int(first_steady[0]) if first_steady.size else b
        overshoot.append(float(dm[a:max(settle, a + 1)].max()))
        if deep - a >= 3:
            k_load.append(float(np.polyfit(dm[a:deep + 1], fh[a:deep + 1], 1)[0]))
        hold = float(np.median(fh[a:b][first_steady])) if first_steady.size else float(fh[a:b].max())
        reached = np.flatnonzero(fh[a:b] >= 0.5 * hold) if hold > PUSHING_N else np.array([], dtype=int)
        if reached.size:
            i = a + int(reached[0])
            onset.append((i - a) * h_s)
            v_in = float(np.mean(vn[a:a + w_speed]))
            j = min(i + 1, N - w_rate)
            if v_in > 0 and j > a:
                rate = (fh[a + w_rate:j + w_rate] - fh[a:j]) / (w_rate * h_s)
                hardness.append(float(rate.max()) / v_in)
        else:
            onset.append(math.inf)
    out["entries"] = len(overshoot)
    out["loading_stiffness_npm"] = float(np.median(k_load)) if k_load else math.nan
    out["rate_hardness_npm"] = min(hardness) if hardness else math.nan
    out["force_onset_latency_s"] = max(onset) if onset else math.nan
    out["overshoot_m"] = max(overshoot) if overshoot else math.nan
    out["loading_stiffness_per_entry_npm"] = k_load
    out["rate_hardness_per_entry_npm"] = hardness
    out["force_onset_latency_per_entry_s"] = onset
    out["overshoot_per_entry_m"] = overshoot
    out["master_contact_losses"] = losses
    holding = trace.get("operator_holding_m")
    pp = []
    if holding is not None:
        settle_n = int(round(HOLD_SETTLE_S / h_s))
        for a, b in _runs(np.asarray(holding, dtype=bool)[:N]):
            if (b - a) * h_s >= HOLD_WINDOW_MIN_S:
                seg = dm[a + settle_n:b]
                pp.append(float(seg.max() - seg.min()))
    out["hold_motion_pp_m"] = max(pp) if pp else math.nan
    out["limit_cycle"] = bool(pp) and max(pp) > HOLD_MOTION_LIMIT_M
    return out


def surface_metrics(trace: dict, h_s: float, environment, release_s: float) -> dict:
    """The contact metrics against the environment's surface; none in free space.

    Parameters
    ----------
    trace : dict
        As for ``contact_metrics``.
    h_s : float
        Sampling period (s).
    environment : EnvironmentConfig
        The ``[environment]`` section; its kind (``common.kinds``) gives the surface.
    release_s : float
        When the operator lets go (s).

    Returns
    -------
    dict
        ``contact_metrics`` of the run, or an empty dict when the kind has no surface.
    """
    surface = ENVIRONMENTS.get(environment.kind).surface(environment)
    if surface is None:
        return {}
    nx, ny, px, py = surface
    return contact_metrics(trace, h_s, (nx, ny), (px, py), release_s)
