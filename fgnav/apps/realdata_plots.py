"""Figures of a real-data run: tracks over the truth, errors over time, weights / flags."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from fgnav import geodesy  # noqa: E402
from fgnav.atomic import atomic_write  # noqa: E402

__all__ = ["write_figures"]


def _save(fig, path: Path) -> Path:
    atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=110), binary=True)
    plt.close(fig)
    return path


def _plane(pos, truth, gnss):
    """Horizontal coordinates [m] for plotting (ENU at the first truth point for GNSS)."""
    if not gnss:
        return pos
    ref = truth.pos_m[0] if truth is not None else pos[np.flatnonzero(
        np.all(np.isfinite(pos), axis=1))[0]]
    R = geodesy.R_en_from_lla(geodesy.ecef_to_lla(ref))
    return (pos - ref) @ R


def write_figures(out: Path, rows, truth, errors: dict, meas: dict, gnss: bool) -> list[Path]:
    """``track.png``, ``error_time.png`` (with truth) and ``weights.png`` into ``out``."""
    out = Path(out)
    paths = []
    fig, ax = plt.subplots(figsize=(7, 6))
    if truth is not None:
        t = _plane(truth.pos_m, truth, gnss)
        ax.plot(t[:, 0], t[:, 1], "k-", lw=2.5, label="truth")
    for r in rows:
        p = _plane(r.pos, truth, gnss)
        ax.plot(p[:, 0], p[:, 1], lw=0.8, label=r.name)
    ax.set_xlabel("east [m]" if gnss else "x [m]")
    ax.set_ylabel("north [m]" if gnss else "y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=6, ncol=2)
    paths.append(_save(fig, out / "track.png"))
    if truth is not None and errors:
        fig, ax = plt.subplots(figsize=(9, 4))
        for name, d in errors.items():
            ax.plot(truth.t_s, np.linalg.norm(d[:, :2], axis=1), lw=0.8, label=name)
        ax.set_xlabel("time [s]")
        ax.set_ylabel("2-D error [m]")
        ax.set_yscale("log")
        ax.legend(fontsize=6, ncol=3)
        paths.append(_save(fig, out / "error_time.png"))
    weighted = [r for r in rows if r.weight is not None and r.name.split(":")[1] != "none"]
    if weighted:
        fig, axes = plt.subplots(len(weighted), 1, figsize=(9, 1.4 * len(weighted) + 1),
                                 sharex=True, squeeze=False)
        for ax, r in zip(axes[:, 0], weighted, strict=True):
            ax.scatter(meas["t_s"], r.weight, s=1.5, c=r.weight, cmap="viridis", vmin=0,
                       vmax=1)
            ax.set_ylim(-0.05, 1.05)
            ax.set_ylabel(r.name, fontsize=7)
        axes[-1, 0].set_xlabel("time [s]")
        fig.suptitle("per-measurement weight (0: rejected / flagged NLOS, 1: full)")
        paths.append(_save(fig, out / "weights.png"))
    return paths
