"""Paper-style figures (Figs. 3-10) from a record, for sarc-sim, sarcd and sarcdump records alike.

Figures that need the plant's truth (friction, |omega|) are drawn only when the record has it.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

Cols = dict[str, np.ndarray]


def _has(cols: Cols, name: str) -> bool:
    return name in cols and len(cols[name]) > 0 and not np.isnan(cols[name]).all()


def _save(fig: plt.Figure, path: Path, written: list[Path]) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)


def _pair(cols: Cols, actual: str, desired: str, ylabel: str, title: str, path: Path,
          written: list[Path], tmax: float | None = None) -> None:
    t = cols["t"]
    m = t <= tmax if tmax is not None else slice(None)
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(t[m], cols[desired][m], ":", color="k", lw=1.5, label="desired")
    ax.plot(t[m], cols[actual][m], "-", color="C0", lw=1.2, label="actual")
    ax.set(xlabel="time (s)", ylabel=ylabel, title=title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    _save(fig, path, written)


def render(cols: Cols, outdir: str | Path, *, label: str = "SARC",
           truth: dict[str, float] | None = None, pd_cols: Cols | None = None,
           friction_loops: bool = False) -> list[Path]:
    """Write the figures into ``outdir``; returns the files written.

    ``friction_loops`` adds friction against velocity, for a dynamic friction model: its
    presliding and frictional-lag loops.
    """
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    t = cols["t"]
    if pd_cols is not None:
        _pd_figure(pd_cols, out / "fig03_pd_sticking.png", written)
    _pair(cols, "q", "qd", "position (rad)", f"Fig. 4: {label} position",
          out / "fig04_position.png", written)
    zoom = min(float(t[-1]), 2.0) if len(t) else 0.0
    _pair(cols, "q", "qd", "position (rad)", f"Fig. 5: {label} position, first {zoom:g} s",
          out / "fig05_position_zoom.png", written, tmax=zoom)
    vel = "qdot_true" if _has(cols, "qdot_true") else "qdot"
    _pair(cols, vel, "qd_dot", "velocity (rad/s)", f"Fig. 6: {label} velocity",
          out / "fig06_velocity.png", written)
    _pair(cols, vel, "qd_dot", "velocity (rad/s)", f"Fig. 7: {label} velocity, first {zoom:g} s",
          out / "fig07_velocity_zoom.png", written, tmax=zoom)

    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(t, cols["i"], ":", color="C1", lw=1.2, label="applied current i")
    if _has(cols, "friction"):
        ax.plot(t, cols["friction"], "-", color="C0", lw=1.2, label="friction torque")
    ax.set(xlabel="time (s)", ylabel="torque as current (A)",
           title="Fig. 8: friction torque and applied torque")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    _save(fig, out / "fig08_friction_torque.png", written)

    if _has(cols, "J_hat"):
        # A record rebuilt from CAN frames has only the estimates ControllerStatus carries.
        names = [n for n in (("J_hat", "J_hat (A s²/rad)"), ("Bk_hat", "Bk_hat (A s/rad)"),
                             ("tau_st_hat", "tau_st_hat (A)")) if _has(cols, n[0])]
        fig, axes = plt.subplots(len(names), 1, figsize=(8, 2.4 * len(names) + 0.5),
                                 sharex=True, squeeze=False)
        axes = axes[:, 0]
        for ax, (col, ylabel) in zip(axes, names, strict=True):
            ax.plot(t, cols[col], color="C0", label="estimate")
            if truth and col in truth:
                ax.axhline(truth[col], color="k", ls="--", lw=1, label=f"true {truth[col]:g}")
            ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3)
            ax.legend(loc="best")
        axes[0].set_title("Fig. 9: parameter adaptation")
        axes[-1].set_xlabel("time (s)")
        _save(fig, out / "fig09_adaptation.png", written)

        fig, ax = plt.subplots(figsize=(8, 4))
        if _has(cols, "omega_abs"):
            ax.plot(t, cols["omega_abs"], ":", color="C1", lw=1.2, label="|ω| uncancelled residual")
        ax.plot(t, cols["rho_hat"], "-", color="C0", lw=1.2, label="ρ^ bounding function")
        ax.set(xlabel="time (s)", ylabel="torque as current (A)",
               title="Fig. 10: upper-bounding function and residual")
        ax.grid(alpha=0.3)
        ax.legend(loc="best")
        _save(fig, out / "fig10_rho_vs_omega.png", written)

    fig, ax = plt.subplots(figsize=(8, 4))
    err = np.abs(cols["q"] - cols["qd"])
    ax.semilogy(t, np.maximum(err, 1e-9), color="C0", lw=0.8, label=f"|e| {label}")
    if pd_cols is not None:
        pe = np.abs(pd_cols["q"] - pd_cols["qd"])
        ax.semilogy(pd_cols["t"], np.maximum(pe, 1e-9), color="C3", lw=0.8, label="|e| PD")
    ax.set(xlabel="time (s)", ylabel="|q - qd| (rad)", title="Tracking error (log scale)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="best")
    _save(fig, out / "tracking_error_log.png", written)
    if friction_loops and _has(cols, "friction") and _has(cols, "qdot_true"):
        _friction_velocity(cols, out / "fig11_friction_velocity.png", written)
    return written


def axes_figure(records: Mapping[int, Cols], labels: Mapping[int, str]) -> plt.Figure:
    """Several axes of one session side by side: one row per node (position against its
    reference, |e| on a log scale, the commanded current), rows in node order."""
    nodes = sorted(records)
    fig, grid = plt.subplots(len(nodes), 3, figsize=(13, 2.8 * len(nodes) + 0.6),
                             squeeze=False)
    for row, node in zip(grid, nodes, strict=True):
        cols, label = records[node], labels[node]
        t = cols["t"]
        pos, err, cur = row
        pos.plot(t, cols["qd"], ":", color="k", lw=1.5, label="desired")
        pos.plot(t, cols["q"], "-", color="C0", lw=1.2, label="actual")
        pos.set(ylabel="position (rad)", title=f"node {node}: {label} position")
        pos.legend(loc="best")
        err.semilogy(t, np.maximum(np.abs(cols["q"] - cols["qd"]), 1e-9), color="C0", lw=0.8)
        err.set(ylabel="|q - qd| (rad)", title=f"node {node}: tracking error")
        cur.plot(t, cols["i"], color="C1", lw=0.8)
        cur.set(ylabel="current (A)", title=f"node {node}: commanded current")
        for ax in row:
            ax.grid(alpha=0.3)
    for ax in grid[-1]:
        ax.set_xlabel("time (s)")
    return fig


def render_axes(records: Mapping[int, Cols], outdir: str | Path,
                labels: Mapping[int, str]) -> list[Path]:
    """A session of several axes: each node's figures in ``outdir/node<N>/`` and
    ``axes.png``, one row per node."""
    out = Path(outdir)
    written: list[Path] = []
    for node, cols in sorted(records.items()):
        written += render(cols, out / f"node{node}", label=labels[node])
    _save(axes_figure(records, labels), out / "axes.png", written)
    return written


def _friction_velocity(cols: Cols, path: Path, written: list[Path]) -> None:
    v, f = cols["qdot_true"][1:], cols["friction"][1:]  # the first sample has no friction yet
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, mask, title in ((axes[0], slice(None), "whole run"),
                            (axes[1], np.abs(v) < 0.1, "|q'| < 0.1 rad/s: presliding, lag")):
        ax.plot(v[mask], f[mask], ".", ms=1.5, color="C0")
        ax.set(xlabel="velocity q' (rad/s)", ylabel="friction (A)", title=title)
        ax.grid(alpha=0.3)
    fig.suptitle("Friction against velocity")
    _save(fig, path, written)


def _pd_figure(cols: Cols, path: Path, written: list[Path]) -> None:
    t = cols["t"]
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(t, cols["qd"], ":", color="k", lw=1.5, label="desired")
    ax.plot(t, cols["q"], "-", color="C3", lw=1.2, label="actual (PD)")
    if _has(cols, "qdot_true"):
        stuck = cols["qdot_true"] == 0.0
        lo, hi = float(np.min(cols["qd"])), float(np.max(cols["qd"]))
        ax.fill_between(t, lo, hi, where=stuck, color="C3", alpha=0.12, label="stuck")
    ax.set(xlabel="time (s)", ylabel="position (rad)",
           title="Fig. 3: PD control sticks at velocity reversals")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    _save(fig, path, written)
