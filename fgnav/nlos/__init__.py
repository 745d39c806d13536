"""NLOS handling of UWB ranges: identification and compensation (thesis ch. 5), trilateration
and (improved) residual weighting RWGH (thesis ch. 6)."""

from fgnav.nlos.detect import (
    ALPHA_TABLE_5_1,
    NlosDetector,
    alpha_for_satellites,
    compensate,
)
from fgnav.nlos.residual_weighting import RwghResult, improved_rwgh, rwgh

__all__ = [
    "ALPHA_TABLE_5_1",
    "NlosDetector",
    "RwghResult",
    "alpha_for_satellites",
    "compensate",
    "improved_rwgh",
    "rwgh",
]
