"""The Python-side copy of a graph: every keyframe's factors and the initial guesses, kept for
rebuilds, re-anchorings and batch optimisation."""

from __future__ import annotations

import gtsam
import numpy as np

__all__ = ["FactorStore", "subset_values", "MEASUREMENT_KINDS"]

MEASUREMENT_KINDS = ("gnss", "uwb")
"""Factor kinds a failure recovery may drop from a keyframe."""


class FactorStore:
    """Factors by keyframe and initial guesses of one run.

    Attributes
    ----------
    t_kf : ndarray (K,)
        Keyframe times [s].
    factors_by_kf : list
        Per keyframe, a list of ``(factor, kind)`` in the order they were added; None once a
        back-end no longer needs them.
    values : gtsam.Values
        Initial guesses of the variables a rebuild may need.
    chain_start_prior : dict
        Chained wingman point or pseudorange-correction key -> the prior it would start a
        chain with (kept only for back-ends whose window may cut a chain).
    carried_information : dict
        Keyframe -> factors on its corrections with what the wingmen sharing theirs knew
        before it (:func:`.factors_gnss_error.carried_information`), for a rebuild whose window
        starts the correction chains there (kept with ``chain_start_prior``).
    """

    def __init__(self, t_kf: np.ndarray):
        self.t_kf = t_kf
        self.factors_by_kf: list[list | None] = []
        self.values = gtsam.Values()
        self.chain_start_prior: dict = {}
        self.carried_information: dict = {}

    def append(self, graph: gtsam.NonlinearFactorGraph, kinds: list[str]) -> None:
        """Record the next keyframe's factors (``graph``) with their kinds."""
        self.factors_by_kf.append(list(zip([graph.at(i) for i in range(graph.size())],
                                           kinds, strict=True)))

    def drop_measurements(self, k: int) -> None:
        """Remove keyframe ``k``'s GNSS and UWB factors for good."""
        self.factors_by_kf[k] = [(f, kind) for f, kind in self.factors_by_kf[k]
                                 if kind not in MEASUREMENT_KINDS]

    def forget_keyframe(self, k: int) -> None:
        """Forget the initial guesses and chain-start priors of keyframe ``k``'s variables."""
        for key in [key for key in self.values.keys() if gtsam.LabeledSymbol(key).index() == k]:
            self.values.erase(key)
        for key in [key for key in self.chain_start_prior
                    if gtsam.LabeledSymbol(key).index() == k]:
            del self.chain_start_prior[key]
        self.carried_information.pop(k, None)

    def forget_before(self, k: int) -> None:
        """Forget the initial guesses (not the chain-start priors) of variables of keyframes
        before ``k``."""
        for key in [key for key in self.values.keys() if gtsam.LabeledSymbol(key).index() < k]:
            self.values.erase(key)


def subset_values(values: gtsam.Values, keys) -> gtsam.Values:
    """The values of ``keys`` (Values has no generic per-key copy in Python: filter a copy)."""
    full = gtsam.Values(values)
    keep = set(int(k) for k in keys)
    all_keys = full.keys()
    for key in all_keys:
        if int(key) not in keep:
            full.erase(key)
    return full
