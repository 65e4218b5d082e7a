"""Figures of merit from a record, shared by sarc-sim --json and sarcd --summary.

Tracking errors use the position the controller measured (column ``q``), the only one the
daemon has, so simulator and daemon figures compare like for like.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sarcd.control import ESTIMATES


def _window(t: np.ndarray, e: np.ndarray, lo: float, hi: float) -> tuple[float, float]:
    m = (t >= lo - 1e-9) & (t <= hi + 1e-9)
    if not m.any():
        return float("nan"), float("nan")
    w = e[m]
    return float(np.sqrt(np.mean(w * w))), float(np.max(np.abs(w)))


def tracking(cols: dict[str, np.ndarray]) -> dict[str, float]:
    """rms_error/max_error over [0,T] ("_all"), [T/2,T] ("_half") and [T-1,T] ("_last_1s")."""
    t = cols["t"]
    e = cols["q"] - cols["qd"]
    out: dict[str, float] = {}
    if len(t) == 0:
        return out
    t0, T = float(t[0]), float(t[-1])
    for name, lo in (("all", t0), ("half", t0 + (T - t0) / 2), ("last_1s", max(t0, T - 1.0))):
        rms, mx = _window(t, e, lo, T)
        out[f"rms_error_{name}"] = rms
        out[f"max_error_{name}"] = mx
    return out


def current_rms_diff(i: np.ndarray) -> dict[str, float]:
    """RMS of the sample-to-sample change of the current in the first and last 10%."""
    d = np.diff(i)
    n = max(1, len(d) // 10)
    if len(d) == 0:
        return {"first_10pct": float("nan"), "last_10pct": float("nan")}
    return {"first_10pct": float(np.sqrt(np.mean(d[:n] ** 2))),
            "last_10pct": float(np.sqrt(np.mean(d[-n:] ** 2)))}


def final_estimates(cols: dict[str, np.ndarray]) -> dict[str, float]:
    """The last row's estimates, keyed by the record's column names; those the law does not
    have (NaN) are left out, so a PD run gives {}."""
    if len(cols["t"]) == 0:
        return {}
    return {k: float(cols[k][-1]) for k in ESTIMATES if k in cols and not np.isnan(cols[k][-1])}


def summary(cols: dict[str, np.ndarray], period: float) -> dict[str, Any]:
    """Everything sarc-sim --json reports about a run (the daemon adds its loop figures)."""
    t = cols["t"]
    out: dict[str, Any] = tracking(cols)
    out["samples"] = len(t)
    out["duration_s"] = float(t[-1] - t[0]) if len(t) else 0.0
    out["current_rms_diff"] = current_rms_diff(cols["i"])
    out["peak_current"] = float(np.max(np.abs(cols["i"]))) if len(t) else 0.0
    out["final_estimates"] = final_estimates(cols)
    qdot_true = cols["qdot_true"]
    if len(t) and not np.isnan(qdot_true).all():
        # Truly stuck: the plant's velocity is exactly zero (the integrator stops it there).
        out["stuck_time_s"] = float(np.count_nonzero(qdot_true == 0.0) * period)
        half = (t >= t[0] + (t[-1] - t[0]) / 2) & (qdot_true != 0.0)
        if half.any() and not np.isnan(cols["rho_hat"][half]).all():
            covered = cols["rho_hat"][half] >= cols["omega_abs"][half]
            out["rho_covers_omega_fraction"] = float(np.mean(covered))
    else:
        out["stuck_time_s"] = float(np.count_nonzero(cols["stuck"] > 0) * period)
    return out
