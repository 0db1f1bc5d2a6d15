"""How a featurizer's vectors are laid out: the generic features Phi first, then mid-level columns.

The CNN featurizer sends, per mask, Phi (what the graph and the projection Gamma are built on) followed
by a mid-level descriptor (the pooled output of an earlier stage of the same network) that only the
final sequence partition reads (services.grapher.partition.joint_embedding). One vector travels on the
wire, in the feature cache and in the stores; each consumer (rws eval, the grapher, the trainer) splits it
here, by the extractor's name that every feature message carries.
"""
from __future__ import annotations

import numpy as np

# extractor name -> (Phi columns, mid-level columns) of the vectors it sends; an extractor not listed sends Phi only
LAYOUTS: dict[str, tuple[int, int]] = {"efficientnet-lite0": (1280, 112)}


def split_mid_level(features: np.ndarray, extractor: str) -> tuple[np.ndarray, np.ndarray]:
    """(Phi, mid-level) column views of ``features`` (n, d) sent by ``extractor``.

    The mid-level part is (n, 0) for an extractor without one, and for vectors of Phi's width alone
    (features computed before the mid-level columns existed). Raises ValueError for any other width.
    """
    features = np.asarray(features)
    if features.ndim != 2:
        raise ValueError(f"features must be a 2-d array, got shape {features.shape}")
    phi, mid = LAYOUTS.get(extractor, (features.shape[1], 0))
    if features.shape[1] == phi:
        return features, features[:, :0]
    if features.shape[1] != phi + mid:
        raise ValueError(f"{extractor!r} features have {phi} columns of Phi and {mid} mid-level columns, "
                         f"not {features.shape[1]}")
    return features[:, :phi], features[:, phi:]
