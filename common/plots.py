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


def write_all(trace: dict, out: Path, title: str = "") -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    t = trace["t_s"]
    paths = []
    sides = (("m", "master"), ("s", "slave"))

    # figures 3-4: position estimation error per side
    fig, ax = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    for a, (k, name) in zip(ax, sides):
        err = trace[f"chi_{k}"] - trace[f"chi_hat_{k}"]
        for i, lab in enumerate(("x", "y", "phi")):
            a.plot(t, err[:, i] * 1e3, lw=0.7, label=lab)
        a.set_ylabel(f"{name}\nerror (mm, mrad)")
        a.legend(loc="upper right", fontsize=8)
    ax[0].set_title(f"{title} position estimation error chi - chi^ (Fig. 3-4)")
    ax[-1].set_xlabel("t (s)")
    paths.append(_save(fig, out / "position_estimation_error.png"))

    # figures 5-6: disturbance estimation error per side
    fig, ax = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    for a, (k, name) in zip(ax, sides):
        err = trace[f"theta_hat_{k}"] - trace[f"theta_true_{k}"]
        for i, lab in enumerate(("x", "y", "phi")):
            a.plot(t, err[:, i], lw=0.6, label=lab)
        a.set_ylabel(f"{name}\n(m/s^2, rad/s^2)")
        lim = np.nanpercentile(np.abs(err), 99.5) * 1.5 if np.isfinite(err).any() else 1
        a.set_ylim(-lim, lim)
        a.legend(loc="upper right", fontsize=8)
    ax[0].set_title(f"{title} lumped disturbance estimation error Theta^ - Theta (Fig. 5-6)")
    ax[-1].set_xlabel("t (s)")
    paths.append(_save(fig, out / "disturbance_estimation_error.png"))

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

    # sliding variables with the switching band
    fig, ax = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    for a, (k, name) in zip(ax, sides):
        for i, lab in enumerate(("x", "y", "phi")):
            a.plot(t, trace[f"s_{k}"][:, i], lw=0.6, label=lab)
        band = trace.get(f"band_{k}")
        if band is not None:
            b = float(np.max(band))
            a.axhspan(-b, b, color="0.85", zorder=0, label="switching band")
        a.set_ylabel(f"s, {name}")
        a.legend(loc="upper right", fontsize=8)
    ax[0].set_title(f"{title} sliding variables")
    ax[-1].set_xlabel("t (s)")
    paths.append(_save(fig, out / "sliding_variables.png"))

    # control forces
    fig, ax = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    for a, (k, name) in zip(ax, sides):
        for i, lab in enumerate(("u_x (N)", "u_y (N)", "u_phi (N m)")):
            a.plot(t, trace[f"u_{k}"][:, i], lw=0.6, label=lab)
        a.set_ylabel(name)
        a.legend(loc="upper right", fontsize=8)
    ax[0].set_title(f"{title} control forces")
    ax[-1].set_xlabel("t (s)")
    paths.append(_save(fig, out / "control_forces.png"))
    return paths
