"""Precomputed panorama features for agent training: the one feature bank of :mod:`avln.bank`.

Kept as an import path for the training pipeline and old code; the bank, its HDF5 format and the
extraction live in :mod:`avln.bank`.
"""

from ..bank import FeatureBank, extract_features, vit_fingerprint

__all__ = ["FeatureBank", "extract_features", "vit_fingerprint"]
