"""Figures of ``fgnav gnss`` (matplotlib, Agg, PNG written atomically):

* ``enu_errors.png``: East, North, Up error vs time of every solution (with a marker only);
* ``skyplot.png``: azimuth/elevation tracks of the satellites SPP used;
* ``residuals.png``: SPP post-fit pseudorange residuals per satellite vs time.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fgnav import geodesy
from fgnav.figures import plt
from fgnav.figures import save_png as _save

__all__ = ["write_figures"]


def _enu_errors(out, spp, graphs, t_all, marker):
    lla0 = geodesy.ecef_to_lla(marker)
    t0 = t_all[0]
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    ok = [e for e in spp if e.ok]
    curves = [("spp", np.array([e.t_rx_s for e in ok]), np.array([e.r_e_m for e in ok]))]
    for kind, sol in graphs.items():
        curves.append((f"graph-{kind} causal", t_all, sol.r_causal_e_m))
        curves.append((f"graph-{kind} smoothed", t_all, sol.r_smoothed_e_m))
    for name, t, r in curves:
        enu = geodesy.ecef_to_enu(r, lla0)
        for i, ax in enumerate(axes):
            ax.plot(t - t0, enu[:, i], lw=0.9, label=name,
                    ls="-" if "causal" in name or name == "spp" else "--")
    for ax, lab in zip(axes, ("East", "North", "Up"), strict=True):
        ax.set_ylabel(f"{lab} error (m)")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time since first epoch (s)")
    axes[0].legend(fontsize=7, ncol=3)
    return _save(fig, out / "enu_errors.png")


def _skyplot(out, spp):
    fig = plt.figure(figsize=(6, 6))
    ax = fig.add_subplot(projection="polar")
    ax.set_theta_zero_location("N")
    ax.set_theta_direction(-1)
    tracks = {}
    for e in spp:
        if not e.ok:
            continue
        for i in np.flatnonzero(e.used):
            tracks.setdefault(e.meas.sats[i], []).append((e.model.az[i], e.model.el[i]))
    for sat, pts in sorted(tracks.items()):
        a = np.array(pts)
        zen = 90.0 - np.degrees(a[:, 1])
        ax.plot(a[:, 0], zen, lw=2, marker="o", markevery=[-1], ms=3)
        ax.annotate(sat, (a[-1, 0], zen[-1]), fontsize=7)
    ax.set_rlim(0, 90)
    ax.set_rticks([0, 30, 60, 80])
    ax.set_yticklabels(["90", "60", "30", "10"])
    ax.set_title("satellites used (elevation deg)")
    return _save(fig, out / "skyplot.png")


def _residuals(out, spp, t0):
    fig, ax = plt.subplots(figsize=(9, 5))
    per = {}
    for e in spp:
        if not e.ok:
            continue
        for i in np.flatnonzero(e.used):
            per.setdefault(e.meas.sats[i], []).append((e.t_rx_s - t0, e.residual_m[i]))
    cmap = plt.get_cmap("tab20")
    for i, (sat, pts) in enumerate(sorted(per.items())):
        a = np.array(pts)
        ax.plot(a[:, 0], a[:, 1], lw=0.9, label=sat, color=cmap(i % 20),
                ls="-" if sat[0] == "G" else "--")
    ax.set_xlabel("time since first epoch (s)")
    ax.set_ylabel("SPP post-fit residual (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, ncol=6)
    return _save(fig, out / "residuals.png")


def write_figures(out_dir, spp, graphs, t_all, marker) -> list:
    """Write the module's figures into ``out_dir``; returns their paths."""
    out = Path(out_dir)
    paths = [_skyplot(out, spp), _residuals(out, spp, t_all[0])]
    if marker is not None:
        paths.insert(0, _enu_errors(out, spp, graphs, t_all, marker))
    return paths
