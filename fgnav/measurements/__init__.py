"""Measurements and their contracts: the swarm dataset (``.npz``) and the real-data loaders.

Everything here describes what sensors measured (and, optionally, the truth that scores it); no
estimator, simulator or solver lives in this layer.
"""

from fgnav.measurements.contract import (
    FORMAT_VERSION,
    MEASUREMENT_ARRAYS,
    OPTIONAL_TRUTH_ARRAYS,
    SPEC_FIELDS,
    TRUTH_ARRAYS,
    SensorSpec,
    Truth,
)
from fgnav.measurements.dataset import Dataset
from fgnav.measurements.npzfile import convert_v1, load_dataset, npz_path, save_dataset

__all__ = [
    "FORMAT_VERSION",
    "MEASUREMENT_ARRAYS",
    "OPTIONAL_TRUTH_ARRAYS",
    "SPEC_FIELDS",
    "TRUTH_ARRAYS",
    "Dataset",
    "SensorSpec",
    "Truth",
    "convert_v1",
    "load_dataset",
    "npz_path",
    "save_dataset",
]
