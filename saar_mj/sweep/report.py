"""The sweep's outputs: runs.csv, the aggregate in sweep.json, and sweep.png (each written atomically)."""

from __future__ import annotations

import csv
import json
import os
import sys
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from .spec import GAINS
from .tasks import EXTRA_COLUMNS, SUMMARY_COLUMNS


NOT_REPRODUCIBLE = ("wall_s",)  # columns that differ between two identical sweeps


def columns(rows: list[dict]) -> list[str]:
    """CSV column order: run, seed, perturbation values and kappa, then the summary fields."""
    first = ["run", "seed", "kappa", "attack_amp_scale", "attack_rate_scale", "attack_rate_offset", *GAINS,
             "x0_shift_max", "x0_min_separation", "x0_redraws"]
    dx = [k for k in (rows[0] if rows else {}) if k.startswith("dx0_")]
    return first + dx + list(SUMMARY_COLUMNS) + list(EXTRA_COLUMNS)


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)  # shortest round-trip text (nan, inf included)
    return str(value)


def _atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_csv(path: Path, rows: list[dict]) -> None:
    """``runs.csv``: one row per run, sorted by run index, written atomically."""
    rows = sorted(rows, key=lambda r: r["run"])
    cols = columns(rows)

    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(cols)
            for r in rows:
                w.writerow([_cell(r.get(c)) for c in cols])

    _atomic_write(path, write)


def _finite(values: Iterable[Any]) -> np.ndarray:
    arr = np.array([v for v in values if isinstance(v, (int, float)) and not isinstance(v, bool)], dtype=float)
    return arr[np.isfinite(arr)]


def aggregate(rows: list[dict], d_s: float, runs_planned: int, ec_tail_bound: float | None = None) -> dict:
    """Counts and statistics over the rows (see ``saar-mj sweep --help``)."""
    status = [r["status"] for r in rows]
    completed = [r for r in rows if r["status"] == "completed"]
    # the tail of a run that did not complete is not a trusted tail of the scene: over every run it
    # counts as unbounded (+inf, so a percentile is null once that share of runs did not complete);
    # the same statistics over completed runs alone are given beside
    tail = _finite(r["ec_norm_tail_max"] for r in completed)
    tail_all = np.concatenate([tail, np.full(len(rows) - len(completed), np.inf)])
    dmin = _finite(r["min_pair_distance"] for r in rows)
    dbody = _finite(r["min_pair_distance_body"] for r in rows)
    kappa = _finite(r["kappa"] for r in rows)

    def stat(arr, fn):
        return float(fn(arr)) if arr.size else None

    def stats(arr):  # percentiles are values of actual runs (the empirical distribution's quantiles)
        return {"max": stat(arr, np.max), **{f"p{q}": stat(arr, lambda a: np.percentile(a, q, method="inverted_cdf"))
                                             for q in (50, 90, 95, 99)}, "min": stat(arr, np.min)}

    def runs_with(key):
        return sum(1 for r in rows if (r.get(key) or 0) > 0)

    agg: dict[str, Any] = {
        "runs": len(rows), "runs_planned": runs_planned,
        "completed": status.count("completed"), "inaccurate": status.count("inaccurate"),
        "non_finite": status.count("non-finite"), "timed_out": status.count("timed-out"),
        "errors": status.count("error"),
        "interrupted": status.count("interrupted"), "physics_fault": status.count("physics-fault"),
        "runs_with_contacts": sum(1 for r in rows if (r["contacts_pairs"] or 0) > 0),
        "runs_with_floor_contacts": sum(1 for r in rows if (r["contacts_floor"] or 0) > 0),
        "runs_below_d_s": sum(1 for r in rows if r["min_pair_distance"] is not None and r["min_pair_distance"] < d_s),
        "runs_below_d_s_body": sum(1 for r in rows if r["min_pair_distance_body"] is not None
                                   and r["min_pair_distance_body"] < d_s),
        "runs_with_qp_infeasible": sum(1 for r in rows if (r["qp_infeasible"] or 0) > 0),
        "runs_with_steps_at_min": runs_with("steps_at_min"),
        "runs_with_qp_switch_steps": runs_with("qp_switch_steps"),
        "runs_with_newton_misses": runs_with("newton_misses"),
        "runs_with_newton_unresolved": runs_with("newton_unresolved"),
        "runs_with_speed_bound_violations": runs_with("speed_bound_violations"),
        # a companion runs only after a run that completed, so a checked run that is inaccurate was flagged by it
        "runs_with_companion": sum(1 for r in rows if r.get("companion_status") is not None),
        "runs_flagged_by_companion": sum(1 for r in rows if r.get("companion_status") is not None
                                         and r["status"] == "inaccurate"),
        "rejected_steps_total": sum(int(r.get("rejected_steps") or 0) for r in rows),
        "d_s": d_s,
        "ec_norm_tail_max": {**stats(tail_all), "runs_not_completed": len(rows) - len(completed)},
        "ec_norm_tail_max_completed": stats(tail),
        "min_pair_distance_min": stat(dmin, np.min),
        "min_pair_distance_body_min": stat(dbody, np.min),
        "max_tracking_error_max": stat(_finite(r["max_tracking_error"] for r in rows), np.max),
        "runs_with_body_filter_backup": sum(1 for r in rows if (r.get("body_filter_backup_steps") or 0) > 0),
        "max_accel_error_max": stat(_finite(r.get("max_accel_error") for r in rows), np.max),
        # the quadrotor guarantee's condition (the prediction error within the lag error D allows); None without a lag
        "runs_with_condition_failed": sum(1 for r in rows if r.get("body_filter_condition_held") is False),
        "body_filter_prediction_error_max": stat(_finite(r.get("body_filter_prediction_error") for r in rows), np.max),
        "kappa_range": [stat(kappa, np.min), stat(kappa, np.max)],
    }
    if ec_tail_bound is not None:
        agg["ec_tail_bound"] = ec_tail_bound
        agg["completed_over_ec_tail_bound"] = sum(1 for r in completed if not r["ec_norm_tail_max"] <= ec_tail_bound)
        agg["runs_over_ec_tail_bound"] = len(rows) - sum(1 for r in completed if r["ec_norm_tail_max"] <= ec_tail_bound)
    failed = [{"run": r["run"], "seed": r["seed"], "status": r["status"], "error": r["error"]}
              for r in sorted(rows, key=lambda r: r["run"]) if r["status"] != "completed"]
    agg["not_completed"] = failed[:20]
    return agg


def write_json(path: Path, payload: dict) -> None:
    from ..record.outputs import _jsonable

    def write(tmp: Path) -> None:
        with open(tmp, "w") as fh:
            json.dump(_jsonable(payload), fh, indent=2)
            fh.write("\n")

    _atomic_write(path, write)


def plot(path: Path, rows: list[dict], d_s: float, d_s_reference: float | None, title: str) -> bool:
    """``sweep.png``: the tail bound of ||e_c|| and the minimum distance against kappa.  Returns False
    (with a message on stderr) when matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("saar-mj sweep: sweep.png skipped: matplotlib is not installed "
              "(pip install 'saar-mj[figures]')", file=sys.stderr)
        return False

    def col(key, subset):
        return np.array([np.nan if r[key] is None else float(r[key]) for r in subset], dtype=float)

    ok = [r for r in rows if r["status"] == "completed"]
    bad = [r for r in rows if r["status"] != "completed"]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 6.5), sharex=True, constrained_layout=True)
    ax1.scatter(col("kappa", ok), col("ec_norm_tail_max", ok), s=14, color="tab:blue",
                label=f"completed ({len(ok)})")
    for k, kap in enumerate(col("kappa", bad)):  # a stopped run has no tail: mark its kappa
        ax1.axvline(kap, color="tab:red", lw=0.8, ls=":",
                    label=f"not completed ({len(bad)})" if k == 0 else None)
    tail = col("ec_norm_tail_max", ok)
    if np.isfinite(tail).any() and np.nanmax(tail) > 20 * max(np.nanmin(tail), 1e-12):
        ax1.set_yscale("log")
    ax1.set_ylabel("tail max of ||e_c|| (m)")
    ax1.set_title(title, fontsize=10)
    ax1.legend(loc="best", fontsize=8)
    ax1.grid(alpha=0.3)

    contact = np.array([(r["contacts_pairs"] or 0) > 0 for r in rows], dtype=bool)
    done = np.array([r["status"] == "completed" for r in rows], dtype=bool)
    kap = col("kappa", rows)
    dref = col("min_pair_distance", rows)
    ax2.scatter(kap[~contact & done], dref[~contact & done], s=14, color="tab:blue", label="reference")
    if contact.any():
        ax2.scatter(kap[contact], dref[contact], s=22, color="tab:red",
                    label=f"reference, run with pair contacts ({int(contact.sum())})")
    body = col("min_pair_distance_body", rows)
    if np.isfinite(body).any():
        ax2.scatter(kap[done], body[done], s=14, marker="+", color="tab:green", label="bodies (MuJoCo)")
    if (~done).any() and np.isfinite(dref[~done]).any():
        ax2.scatter(kap[~done], dref[~done], s=24, marker="x", color="tab:red",
                    label="reference, up to the stop (not completed)")
    ax2.axhline(d_s, color="k", lw=1, label=f"d_s = {d_s:g} m")
    if d_s_reference is not None and d_s_reference != d_s:
        ax2.axhline(d_s_reference, color="k", lw=1, ls="--", label=f"d_s + margin = {d_s_reference:g} m")
    ax2.set_xlabel("attack growth rate kappa = max rate (1/s)")
    ax2.set_ylabel("min pair distance (m)")
    ax2.legend(loc="best", fontsize=8)
    ax2.grid(alpha=0.3)

    def save(tmp: Path) -> None:
        fig.savefig(tmp, dpi=120, format="png")

    try:
        _atomic_write(path, save)
    finally:
        plt.close(fig)
    return True
