"""JSON output: plain JSON types (non-finite numbers as ``null``), written atomically."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from fgnav.atomic import atomic_write

__all__ = ["jsonable", "dumps", "write_json"]


def jsonable(obj):
    """``obj`` in plain JSON types.

    numpy scalars and arrays become Python numbers and lists, tuples become lists, dict keys
    become strings, and NaN / +-inf become ``None`` (JSON ``null``), so the result passes
    ``json.dumps(..., allow_nan=False)``.
    """
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def dumps(obj, *, indent: int | None = 1) -> str:
    """Strict JSON text of :func:`jsonable` ``(obj)``, with a final newline."""
    return json.dumps(jsonable(obj), indent=indent, allow_nan=False) + "\n"


def write_json(path: str | os.PathLike, obj, *, indent: int | None = 1) -> Path:
    """Write :func:`dumps` ``(obj)`` to ``path`` atomically (:func:`fgnav.atomic.atomic_write`).

    The text is built before the file is opened, so an object that cannot be serialised leaves
    no file behind.
    """
    text = dumps(obj, indent=indent)
    return atomic_write(path, lambda fh: fh.write(text))
