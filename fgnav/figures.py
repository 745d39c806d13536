"""Figures as files: matplotlib on its non-interactive Agg backend, PNGs written atomically."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from fgnav.atomic import atomic_write  # noqa: E402

__all__ = ["save_png", "plt"]

DPI = 110
"""Resolution of every figure fgnav writes."""


def save_png(fig, path: str | os.PathLike) -> Path:
    """Render ``fig`` to ``path`` (PNG) atomically and close it; returns the path."""
    path = atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=DPI,
                                                     bbox_inches="tight"), binary=True)
    plt.close(fig)
    return path
