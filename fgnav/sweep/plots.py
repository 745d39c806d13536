"""Sweep figures: host RMSE and improvement factor against each numeric grid key (PNG)."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from fgnav.figures import save_png
from fgnav.sweep.aggregate import csv_cell
from fgnav.sweep.grid import SweepSpec

__all__ = ["axis_label", "plot_aggregates"]

_AXIS_LABELS = {
    "gnss.host_visible": "host visible satellites",
    "gnss.wingman_visible": "wingman visible satellites",
    "uwb.nlos_links": "UWB links NLOS at once",
    "swarm.wingmen": "wingmen",
}
_UNIT_SUFFIXES = (("_mps", "m/s"), ("_deg", "deg"), ("_hz", "Hz"), ("_m", "m"), ("_s", "s"),
                  ("_g", "g"))


def axis_label(key: str) -> str:
    """Plot label of a scenario key, with its unit (from the key's suffix) or [-]."""
    if key in _AXIS_LABELS:
        return f"{_AXIS_LABELS[key]} [-]"
    for suffix, unit in _UNIT_SUFFIXES:
        if key.endswith(suffix):
            return f"{key} [{unit}]"
    return f"{key} [-]"


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _save_figure(fig: Figure, path: Path) -> Path:
    return save_png(fig, path)


def _series(rows, name, mode, key, values, combo, col):
    """x, mean, error bar of one pipeline's curve in one panel."""
    xs, ys, es = [], [], []
    for v in values:
        sel = [r for r in rows if r["pipeline"] == name and r["mode"] == mode and r[key] == v
               and (combo is None or all(r[k] == c for k, c in combo.items()))]
        means = [r[f"{col}_mean"] for r in sel if r[f"{col}_mean"] is not None]
        if not means:
            continue
        xs.append(v)
        ys.append(float(np.mean(means)))
        stds = [r[f"{col}_std"] for r in sel if r[f"{col}_std"] is not None]
        es.append(float(np.mean(stds)) if stds and len(sel) == 1 else 0.0)
    return xs, ys, es


def _figure(spec: SweepSpec, rows: list[dict], key: str, values, others, panels, what: str
            ) -> Figure:
    col = "rmse_3d_m" if what == "rmse" else "factor_3d"
    series = list(dict.fromkeys((r["pipeline"], r["mode"]) for r in rows))
    n = len(panels)
    ncol = min(n, 3)
    nrow = math.ceil(n / ncol)
    fig = Figure(figsize=(4.2 * ncol + 1.8, 3.3 * nrow + 0.6), layout="constrained")
    axes = fig.subplots(nrow, ncol, squeeze=False).ravel()
    for ax, combo in zip(axes, panels, strict=False):
        for i_series, (name, mode) in enumerate(series):
            if what == "improvement" and name == spec.reference:
                continue
            xs, ys, es = _series(rows, name, mode, key, values, combo, col)
            if xs:
                label = name + ("" if mode == "causal" else f" ({mode})")
                ax.errorbar(xs, ys, yerr=es, marker="o", ms=4, capsize=3, lw=1.2,
                            label=label, color=f"C{i_series % 10}")
        ax.set_xlabel(axis_label(key))
        ax.set_yscale("log")
        if what == "rmse":
            ax.set_ylabel("host 3D RMSE [m]")
        else:
            ax.set_ylabel(f"improvement factor vs {spec.reference} [-]")
            ax.axhline(1.0, color="0.5", lw=0.8, ls="--")
        if combo is None:
            ax.set_title("mean over " + ", ".join(k for k, _ in others) if others else "")
        else:
            ax.set_title(", ".join(f"{k} = {csv_cell(v)}" for k, v in combo.items()),
                         fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
    for ax in axes[n:]:
        ax.set_visible(False)
    handles, labels = axes[0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside right upper", fontsize=8)
    fig.suptitle(f"{spec.name}: host {'3D RMSE' if what == 'rmse' else 'improvement'}"
                 f" vs {key} (mean ± std over {len(spec.seeds)} seeds)", fontsize=10)
    return fig


def plot_aggregates(out_dir: Path, spec: SweepSpec, rows: list[dict], max_panels: int = 12
                    ) -> list[Path]:
    """``rmse_vs_<key>.png`` and ``improvement_vs_<key>.png`` for each numeric grid key.

    Host 3D RMSE and improvement factor (mean +/- std over seeds, log scale) of every
    pipeline against the key, one panel per combination of the other grid keys' values; with
    more than ``max_panels`` combinations one panel of the mean over the other keys, without
    error bars. Written atomically with matplotlib's object API (no pyplot); ``rows`` are
    :attr:`fgnav.sweep.aggregate.Aggregate.rows`. Returns the paths written.
    """
    out_dir = Path(out_dir)
    files = []
    for key, values in spec.grid:
        if len(values) < 2 or not all(_is_number(v) for v in values):
            continue
        others = [(k, v) for k, v in spec.grid if k != key]
        combos = [dict(zip([k for k, _ in others], c, strict=True))
                  for c in itertools.product(*(v for _, v in others))]
        panels = [None] if len(combos) > max_panels else combos
        for what in ("rmse", "improvement"):
            fig = _figure(spec, rows, key, values, others, panels, what)
            files.append(_save_figure(fig, out_dir / f"{what}_vs_{key.replace('.', '_')}.png"))
    return files
