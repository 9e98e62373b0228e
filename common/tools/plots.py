"""PNG figures of a lockstep run, in the spirit of the paper's figures 3-8."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

AXES = ("x (m)", "y (m)", "phi (rad)")


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _per_side(trace: dict, series, labels, ylabel, title: str, path: Path, scale: float = 1.0,
              clip: bool = False, band: bool = False) -> Path:
    """One panel per side, three task components each; ``series(k)`` gives the (N, 3) data."""
    t = trace["t_s"]
    fig, ax = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    for a, (k, name) in zip(ax, (("m", "master"), ("s", "slave"))):
        data = series(k)
        for i, lab in enumerate(labels):
            a.plot(t, data[:, i] * scale, lw=0.6, label=lab)
        if clip and np.isfinite(data).any():  # estimation spikes at start would hide the rest
            lim = np.nanpercentile(np.abs(data), 99.5) * 1.5 * scale
            a.set_ylim(-lim, lim)
        if band and trace.get(f"band_{k}") is not None:
            b = float(np.max(trace[f"band_{k}"]))
            a.axhspan(-b, b, color="0.85", zorder=0, label="switching band")
        a.set_ylabel(f"{name}\n{ylabel}")
        a.legend(loc="upper right", fontsize=8)
    ax[0].set_title(title)
    ax[-1].set_xlabel("t (s)")
    return _save(fig, path)


def write_all(trace: dict, out: Path, title: str = "") -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    t = trace["t_s"]
    xyz = ("x", "y", "phi")
    paths = [
        # figures 3-4 and 5-6: estimation errors per side
        _per_side(trace, lambda k: trace[f"chi_{k}"] - trace[f"chi_hat_{k}"], xyz, "error (mm, mrad)",
                  f"{title} position estimation error chi - chi^ (Fig. 3-4)",
                  out / "position_estimation_error.png", scale=1e3),
        _per_side(trace, lambda k: trace[f"theta_hat_{k}"] - trace[f"theta_true_{k}"], xyz,
                  "(m/s^2, rad/s^2)", f"{title} lumped disturbance estimation error Theta^ - Theta (Fig. 5-6)",
                  out / "disturbance_estimation_error.png", clip=True),
        _per_side(trace, lambda k: trace[f"s_{k}"], xyz, "s", f"{title} sliding variables",
                  out / "sliding_variables.png", band=True),
        _per_side(trace, lambda k: trace[f"u_{k}"], ("u_x (N)", "u_y (N)", "u_phi (N m)"), "",
                  f"{title} control forces", out / "control_forces.png"),
    ]

    # figures 7-8: master vs slave trajectories
    fig, ax = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for i, a in enumerate(ax):
        a.plot(t, trace["chi_m"][:, i], label="master")
        a.plot(t, trace["chi_s"][:, i], label="slave", ls="--")
        a.set_ylabel(AXES[i])
    ax[0].legend(loc="upper right")
    ax[0].set_title(f"{title} master and slave end effector (Fig. 7-8)")
    ax[-1].set_xlabel("t (s)")
    paths.append(_save(fig, out / "trajectories.png"))
    return paths


def contact_plot(trace: dict, path: Path, normal, point, title: str = "") -> Path:
    """Contact along the wall normal: master and slave depth, the forces F_h, -F_e and the
    rendered -F_r, and each flow's channel energy W (common.control.architecture)."""
    t = trace["t_s"]
    n = np.asarray(normal, dtype=float)[:2]
    p0 = np.asarray(point, dtype=float)[:2]
    fig, ax = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    ax[0].plot(t, 1e3 * ((trace["chi_m"][:, :2] - p0) @ n), label="master")
    ax[0].plot(t, 1e3 * ((trace["chi_s"][:, :2] - p0) @ n), label="slave", ls="--")
    ax[0].axhline(0.0, color="0.3", lw=0.8, label="wall")
    ax[0].set_ylabel("depth (mm)")
    ax[1].plot(t, trace["f_h_m"][:, :2] @ n, lw=0.8, label="F_h (operator)")
    ax[1].plot(t, -(trace["force_ext_s"][:, :2] @ n), lw=0.8, label="-F_e (wall on slave)")
    ax[1].plot(t, -(trace["f_render_m"][:, :2] @ n), lw=0.8, ls="--", label="-F_r (rendered on master)")
    ax[1].set_ylabel("force along n (N)")
    ax[2].plot(t, trace["energy_left_j"], lw=0.8, label="W left (slave -> master)")
    ax[2].plot(t, trace["energy_right_j"], lw=0.8, label="W right (master -> slave)")
    ax[2].axhline(0.0, color="0.3", lw=0.8)
    ax[2].set_ylabel("channel energy (J)")
    for a in ax:
        a.legend(loc="upper right", fontsize=8)
    ax[0].set_title(title or "contact")
    ax[-1].set_xlabel("t (s)")
    return _save(fig, path)
