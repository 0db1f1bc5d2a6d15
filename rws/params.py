"""The parameters the compared methods of rws eval share, in a module of their own: rws eval's flags are
generated from them without importing torch (rws.evaluate, which uses them, does)."""
from __future__ import annotations

from dataclasses import dataclass

from common.params import param, positive_int
from services.grapher.params import GraphParams, PartitionParams
from services.trainer.params import TrainParams


@dataclass
class MethodParams:
    """Everything the compared methods share."""

    graph: GraphParams = param(default_factory=GraphParams, help="the graph's parameters")
    train: TrainParams = param(default_factory=TrainParams, help="how Gamma is trained")
    n_triplets: int = param(20000, flag="--triplets", type=positive_int,
                            help="sequence triplets sampled per training run (each becomes one mask triplet)")
    positive_self: bool = param(True, help="whether a walk may return the anchor's own sequence as its positive "
                                           "(see random_walk_triplets)")
    kmeans_n_init: int = param(10, type=positive_int, help="k-means restarts behind the labels")
    partition: PartitionParams = param(default_factory=PartitionParams,
                                       help="the sequence partition of the default method (rws-sequence-spectral)")


__all__ = ["MethodParams"]
