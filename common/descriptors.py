"""How a featurizer's vectors are laid out: the generic features Phi first, then mid-level columns, then
depth-shape columns.

The CNN featurizer sends, per mask, Phi (what the graph and the projection Gamma are built on) followed
by a mid-level descriptor (the pooled output of an earlier stage of the same network) and, where the
segmenter sent them, the mask's depth-shape columns (services.segmenter.shape). Only the final sequence
partition reads the last two (services.grapher.partition.joint_embedding); the second graph of ours is built
on the mid-level columns alone. One vector travels on the wire, in the feature cache and in the stores; each
consumer (rws eval, the grapher, the trainer) splits it here, by the extractor's name that every feature
message carries.
"""
from __future__ import annotations

import numpy as np

# extractor name -> (Phi columns, mid-level columns) of the vectors it sends; an extractor not listed sends Phi only
LAYOUTS: dict[str, tuple[int, int]] = {"efficientnet-lite0": (1280, 112)}
# depth-shape columns of a mask (services.segmenter.shape): a described flag, 3 log extents, an 8-bin D2 histogram
SHAPE_COLUMNS = 12


def split_columns(features: np.ndarray, extractor: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Phi, mid-level, depth-shape) column views of ``features`` (n, d) sent by ``extractor``.

    The mid-level part is (n, 0) for an extractor without one and for vectors of Phi's width alone (features
    computed before the mid-level columns existed); the depth-shape part is (n, 0) unless the vector carries
    SHAPE_COLUMNS more columns after the mid-level ones (only a listed extractor's can). Raises ValueError for
    any other width.
    """
    features = np.asarray(features)
    if features.ndim != 2:
        raise ValueError(f"features must be a 2-d array, got shape {features.shape}")
    phi, mid = LAYOUTS.get(extractor, (features.shape[1], 0))
    width = features.shape[1]
    if width == phi:
        return features, features[:, :0], features[:, :0]
    if mid and width in (phi + mid, phi + mid + SHAPE_COLUMNS):
        return features[:, :phi], features[:, phi:phi + mid], features[:, phi + mid:]
    raise ValueError(f"{extractor!r} features have {phi} columns of Phi and {mid} mid-level columns (and "
                     f"{SHAPE_COLUMNS} depth-shape columns where depth was sent), not {width}")


def split_mid_level(features: np.ndarray, extractor: str) -> tuple[np.ndarray, np.ndarray]:
    """(Phi, mid-level) column views of ``features``, the depth-shape columns (if any) left out."""
    phi, mid, _ = split_columns(features, extractor)
    return phi, mid


def carries_shape(extractor: str) -> bool:
    """Whether ``extractor``'s vectors can carry depth-shape columns (its layout is listed)."""
    return extractor in LAYOUTS
