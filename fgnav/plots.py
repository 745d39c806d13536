"""Figures of a run (matplotlib, PNG). A leaf module: nothing in the core imports it.

``write_figures(out_dir, ds, results, warmup_s)`` writes, when the dataset has truth:

* ``errors_xyz.png``: host position error in ECEF x, y, z and its norm vs time, before
  (``ekf:none``) and after NLOS processing (thesis Figs. 7.1-7.4);
* ``error_cdf.png``: CDF of the host 3D position error per pipeline;
* ``nlos_timeline.png``: true vs detected NLOS state per link;
* ``distances.png``: distance fed to the filter vs true distance, wingmen 1, 5, 9;
* ``trajectory.png``: the swarm's paths (top view and height).

Without truth it writes ``trajectory.png`` with the host solutions of the pipelines.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fgnav import geodesy
from fgnav.figures import plt
from fgnav.figures import save_png as _save
from fgnav.metrics import evaluation_times, position_errors

__all__ = ["write_figures"]


def _host_errors(ds, sol, t_eval):
    return position_errors(sol, ds, t_eval)[0]


def fig_errors(ds, results, warmup_s, out: Path):
    t = evaluation_times(ds, 0.0)
    by = {r.name: r for r in results if r.mode == "causal"}
    if "ekf:none" not in by:
        return None
    # after: the run's NLOS-processing causal rows that do not read truth, in run order
    after = [n for n, r in by.items() if r.nlos != "none" and not r.reads_truth][:4]
    fig, axes = plt.subplots(4, 1, figsize=(10, 10), sharex=True)
    curves = [("ekf:none", "tab:red")] + list(zip(after, ("tab:blue", "tab:green",
                                                          "tab:purple", "tab:orange"),
                                                   strict=False))
    for name, color in curves:
        e = _host_errors(ds, by[name].host, t)
        for i, lab in enumerate("xyz"):
            axes[i].plot(t, e[:, i], color=color, lw=0.7, label=name)
            axes[i].set_ylabel(f"{lab} error (m)")
        axes[3].plot(t, np.linalg.norm(e, axis=-1), color=color, lw=0.7, label=name)
    axes[3].set_ylabel("|error| (m)")
    axes[3].set_xlabel("time (s)")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title("Host position error (ECEF axes) before and after NLOS processing")
    for a in axes:
        a.grid(alpha=0.3)
    return _save(fig, out / "errors_xyz.png")


def fig_cdf(ds, results, warmup_s, out: Path):
    t = evaluation_times(ds, warmup_s)
    fig, ax = plt.subplots(figsize=(8, 5))
    # One colour per pipeline (its smoothed row dashed), so no two curves share a style.
    names = list(dict.fromkeys(r.name for r in results))
    cmap = plt.get_cmap("tab10" if len(names) <= 10 else "tab20")
    color = {n: cmap(i % cmap.N) for i, n in enumerate(names)}
    for r in results:
        e = np.linalg.norm(_host_errors(ds, r.host, t), axis=-1)
        x = np.sort(e)
        ax.plot(x, np.arange(1, x.size + 1) / x.size, lw=1.2, color=color[r.name],
                ls="--" if r.mode == "smoothed" else "-",
                label=f"{r.name}{' (' + r.mode + ')' if r.mode != 'causal' else ''}")
    ax.set_xscale("log")
    ax.set_xlabel("host 3D position error (m)")
    ax.set_ylabel("cumulative fraction")
    ax.set_title(f"Error CDF after the {warmup_s:.0f} s warm-up")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    return _save(fig, out / "error_cdf.png")


def fig_nlos_timeline(ds, results, warmup_s, out: Path):
    recs = _records(results)
    rec = recs.get("detect") or next(iter(recs.values()), None)
    fig, ax = plt.subplots(figsize=(11, 0.45 * ds.n_wingmen + 1.5))
    t = ds.t_uwb_s
    for w in range(ds.n_wingmen):
        y = w + 1
        ax.fill_between(t, y - 0.4, y, where=ds.truth.uwb_nlos[w], color="tab:red", step="post",
                        lw=0, label="true NLOS" if w == 0 else None)
        if rec is not None:
            ax.fill_between(t, y, y + 0.4, where=rec.flags[w], color="tab:blue", step="post",
                            lw=0, label="detected" if w == 0 else None)
    ax.set_yticks(range(1, ds.n_wingmen + 1))
    ax.set_ylabel("wingman (link)")
    ax.set_xlabel("time (s)")
    ax.set_title("NLOS timeline: true (lower half) vs detected (upper half)")
    ax.legend(loc="upper right", fontsize=8)
    return _save(fig, out / "nlos_timeline.png")


def fig_distances(ds, results, warmup_s, out: Path):
    recs = _records(results)
    if not recs:
        return None
    links = [w for w in (0, 4, 8) if w < ds.n_wingmen]
    fig, axes = plt.subplots(len(links), 1, figsize=(11, 3 * len(links)))
    axes = np.atleast_1d(axes)
    # Show a window around the first NLOS event of each link, where the processing matters.
    for ax, w in zip(axes, links, strict=True):
        on = np.flatnonzero(ds.truth.uwb_nlos[w])
        c = on[0] if on.size else ds.t_uwb_s.size // 2
        sl = slice(max(0, c - 100), min(ds.t_uwb_s.size, c + 200))
        t = ds.t_uwb_s[sl]
        ax.plot(t, ds.uwb_range_m[w, sl], color="0.6", lw=0.8, label="measured (raw)")
        for (name, rec), color in zip(recs.items(), ("tab:blue", "tab:green", "tab:orange"),
                                      strict=False):
            ax.plot(t, rec.ranges_used[w, sl], color=color, lw=1.0, label=f"fed to filter: {name}")
        ax.plot(t, ds.truth.range_m[w, sl], "k--", lw=1.0, label="true distance")
        ax.set_ylabel(f"wingman {w + 1} (m)")
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper right")
    axes[0].set_title("Reconstructed vs true distance (around each link's first NLOS event)")
    return _save(fig, out / "distances.png")


def _records(results) -> dict:
    """NLOS-processing records of the results, by handling name, in run order."""
    return {r.nlos: r.record for r in results if r.record is not None}


def fig_solutions(ds, results, warmup_s, out: Path):
    """Without truth: every pipeline's host solution, top view and height."""
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(13, 5.5), gridspec_kw={"width_ratios": [1.2, 1]})
    for r in results:
        enu = geodesy.ecef_to_enu(r.host.ecef, ds.origin_lla)
        label = r.name + (f" ({r.mode})" if r.mode != "causal" else "")
        a1.plot(enu[:, 0], enu[:, 1], lw=0.8, label=label)
        a2.plot(r.host.t, enu[:, 2], lw=0.8, label=label)
    a1.set_aspect("equal")
    a1.set_xlabel("East (m)")
    a1.set_ylabel("North (m)")
    a1.set_title("Host solutions (no truth given)")
    a2.set_xlabel("time (s)")
    a2.set_ylabel("Up above the origin (m)")
    for a in (a1, a2):
        a.grid(alpha=0.3)
    a1.legend(fontsize=7)
    return _save(fig, out / "trajectory.png")


def fig_trajectory(ds, results, warmup_s, out: Path):
    enu = geodesy.ecef_to_enu(ds.truth.ecef_m[:, ::100], ds.origin_lla)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(13, 5.5), gridspec_kw={"width_ratios": [1.2, 1]})
    for u in range(ds.n_uavs):
        kw = dict(lw=1.4, color="k", label="host") if u == 0 else dict(lw=0.5, alpha=0.6)
        a1.plot(enu[u, :, 0], enu[u, :, 1], **kw)
        a2.plot(ds.t_imu_s[::100], enu[u, :, 2], **kw)
    a1.set_aspect("equal")
    a1.set_xlabel("East (m)")
    a1.set_ylabel("North (m)")
    a1.set_title("Swarm trajectory (tangent plane at the origin)")
    a2.set_xlabel("time (s)")
    a2.set_ylabel("Up above the origin (m)")
    a2.set_title("Heights")
    for a in (a1, a2):
        a.grid(alpha=0.3)
    a1.legend(fontsize=8)
    return _save(fig, out / "trajectory.png")


def write_figures(out_dir, ds, results, warmup_s: float) -> list[Path]:
    """Write every figure of the run into ``out_dir``; returns the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    figs = ((fig_errors, fig_cdf, fig_nlos_timeline, fig_distances, fig_trajectory)
            if ds.truth is not None else (fig_solutions,))
    for f in figs:
        p = f(ds, results, warmup_s, out)
        if p is not None:
            paths.append(p)
    return paths
