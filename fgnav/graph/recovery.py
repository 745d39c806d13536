"""Failure recovery of a keyframe update.

A failure is an ``IndeterminantLinearSystemException`` (a ``RuntimeError`` in Python) or a
diverging update (the newest position more than ``max_jump_m`` from its IMU prediction). It
is recorded with its time and the key gtsam names, and the back-end is rebuilt from the stored
factors with QR factorisation (:meth:`.backends.Backend.rebuild`); if the rebuild fails or
still diverges, it is retried without the keyframe's GNSS and UWB factors, which are then
dropped for good (later rebuilds and re-anchorings leave them out too); a third failure raises
:class:`GraphFailure`. ``GraphRun.info["failures"]`` lists every event.
"""

from __future__ import annotations

import re
from collections.abc import Callable

from fgnav.errors import SolverError
from fgnav.graph import keys as K
from fgnav.graph.store import FactorStore

__all__ = ["GraphFailure", "Diverged", "key_from_message", "failure_event", "solve_keyframe"]


class GraphFailure(SolverError):
    """The graph could not be solved even after the documented recovery steps."""


class Diverged(Exception):
    """An update moved the newest position too far from its IMU prediction."""


def key_from_message(msg: str) -> str:
    """The key a gtsam message names ("near variable <n>"), described
    (:func:`.keys.describe_key`); the raw number if it does not decode, ``"?"`` if none."""
    m = re.search(r"near variable\s+(\d+)", msg)
    if not m:
        return "?"
    try:
        return K.describe_key(int(m.group(1)))
    except Exception:  # noqa: BLE001 - a key we cannot decode is still reported raw
        return m.group(1)


def failure_event(t_s: float, kind: str, exc: BaseException, recovery: str | None) -> dict:
    """A failure record: time [s], kind, key, message (first 300 characters, whitespace
    collapsed) and, unless None, the recovery taken."""
    event = {"t_s": t_s, "kind": kind, "key": key_from_message(str(exc)),
             "message": " ".join(str(exc).split())[:300]}
    if recovery is not None:
        event["recovery"] = recovery
    return event


def solve_keyframe(backend, store: FactorStore, failures: list, k: int, t_k: float,
                   graph, values, stamps: dict, jump: Callable[[], float],
                   max_jump_m: float) -> None:
    """Update ``backend`` with keyframe ``k``'s ``graph`` and ``values``, recovering from a
    failure as the module describes.

    ``jump()`` reads the newest poses after an update and returns the largest distance [m] of
    a newest position from its IMU prediction. Events are appended to ``failures``; raises
    :class:`GraphFailure` when recovery fails.
    """
    try:
        backend.update(graph, values, stamps)
        dist = jump()
        if dist > max_jump_m:
            raise Diverged(f"position moved {dist:.1f} m from its IMU prediction")
        return
    except (RuntimeError, Diverged) as exc:
        kind = "diverged" if isinstance(exc, Diverged) else "indeterminant"
        failures.append(failure_event(t_k, kind, exc, "rebuild with QR"))
    for drop in (False, True):
        try:
            backend.rebuild(k, t_k, drop_measurements=drop)
            if jump() <= max_jump_m or drop:
                if drop:
                    failures[-1]["recovery"] = ("rebuild with QR without this keyframe's"
                                                " GNSS/UWB factors")
                    store.drop_measurements(k)
                return
        except RuntimeError as exc:
            failures.append(failure_event(t_k, "rebuild failed", exc, None))
    raise GraphFailure(f"graph unsolvable at t = {t_k:.1f} s after recovery: "
                       f"{failures[-1]['message']}")
