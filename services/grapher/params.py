"""The graph's parameters, in a module of their own: the flags of rws eval, rws up and the grapher read them
without importing torch (services.grapher.graph does)."""
from __future__ import annotations

from dataclasses import dataclass

from common.params import non_negative_float, param, parse_lam, positive_int

PLUS_NORMALIZATIONS = ("count", "fraction")      # see graph.shared_cluster_counts
MINUS_REDUCTIONS = ("sum", "mean")               # see graph.viewpoint_distance
GRAPH_BACKENDS = ("auto", "dense", "sparse")     # see builder.use_sparse
CANDIDATE_SOURCES = ("shared-cluster", "neighbors")  # see graph.sparse_candidates
GRAPH_COLUMNS = ("phi", "agreement")             # see builder.agreement_graph
# Up to this many sequences "auto" builds the dense graph: every pair's W- exactly, and bit for bit the graph
# the README's tables were made with (150-316 sequences; CORe50 has 550). Measured with
# benches/bench_graph_scale.py (30 frames x 1280-d, one thread): the two paths take the same time up to 300
# sequences (dense 0.82 / 1.47 s, sparse 0.86 / 1.54 s at 150 / 300), the sparse one is faster from about
# 600 on (7.1 against 5.6 s at 1,000; 23.8 against 18.2 s and 1.86 against 1.39 GB at 3,000), and the dense
# one needs about seven n x n float64 arrays at once (23 GB past 16,000 sequences).
DENSE_MAX_SEQUENCES = 1000
# Up to this many sequences the default labels' partition is dense (PartitionParams.dense_partition_max_sequences):
# the README's data sets (150-550 sequences) keep their labels bit for bit. Measured with
# benches/bench_graph_scale.py --relabel --compare-dense (30 frames x 128-d, K = 20, one thread, a loaded
# machine): dense 0.85 / 7.3 / 15.3 s at 1,000 / 2,000 / 3,000 sequences (about n^2.7 beyond), sparse 0.43 /
# 1.9 / 1.8 s, the same partition (ARI 1.0): the dense path is kept below it for exactness, not speed
PARTITION_DENSE_MAX_SEQUENCES = 2000


def non_negative_int(text: str | int) -> int:
    """An integer >= 0 (argparse type)."""
    value = int(text)
    if value < 0:
        raise ValueError(f"must be >= 0, got {text!r}")
    return value


@dataclass
class GraphParams:
    """Parameters of the similarity graph and its random walk (each field's help says what it means)."""

    n_global_clusters: int = param(500, flag="--global-clusters", type=positive_int,
                                   help="k of the global k-means behind W+ (paper: 500)")
    min_masks_per_cluster: float = param(64.0, help="k is capped at n_masks / this, so that a global cluster can "
                                         "hold the same viewpoint of an object in several sequences (the paper's "
                                         "500 clusters over CORe50's ~165,000 frames hold hundreds each); with k "
                                         "near n_masks every mask is alone and W+ is empty")
    n_viewpoints: int = param(5, flag="--viewpoints", type=positive_int,
                              help="viewpoint centroids per sequence behind W- (paper: 5)")
    lam: float | str = param("auto", type=parse_lam,
                             help="lambda in W = max(lambda W+ - W-, 0) (paper: 0.1 on CORe50 with ResNet50 "
                                  "features), or 'auto': the value at which the median sequence has "
                                  "--target-degree neighbours, since a fixed lambda only means something for one "
                                  "feature scale and one W+ normalisation")
    target_degree: float = param(8.0, help="neighbours of the median sequence that lam='auto' aims at")
    horizon: int = param(3, type=positive_int,
                         help="H of the random walk T^H (paper: 3 on CORe50 and YCB, 5 on RGBD-Object)")
    plus_normalization: str = param("fraction", choices=PLUS_NORMALIZATIONS,
                                    help="W+ as the raw 'count' of cross pairs sharing a cluster (paper) or their "
                                         "'fraction', see shared_cluster_counts")
    minus_reduction: str = param("mean", choices=MINUS_REDUCTIONS,
                                 help="W- as the 'sum' (paper) or the 'mean' of the matched viewpoint distances, "
                                      "see viewpoint_distance")
    binary: bool = param(False, help="keep only the graph's structure (the paper's binary-graph ablation)")
    columns: str = param("agreement", flag="--graph-columns", choices=GRAPH_COLUMNS,
                         help="what ours' graph (rws eval's default method and the live grapher) is built on: "
                              "'phi', the CNN's pooled features (the paper; its rows of rws eval always use it), or "
                              "'agreement': W built on phi and, apart, on the featurizer's mid-level columns, each "
                              "with its own lambda, and joined as their geometric mean sqrt(W_phi W_mid), so that "
                              "two sequences stay linked only where both features link them (on fruits360 and its "
                              "splits, W on phi links similar fruit of different kinds; README, \"A graph both "
                              "features agree on\"); with no mid-level columns, phi")
    partial_track_share: float = param(
        2 / 3, help="ours (the default method and the live grapher): a sequence with fewer masks than this share "
                    "of the median sequence's (a track the segmenter lost part of the way) is neither anchor nor "
                    "positive of a triplet; it stays a negative and is labelled like the others. 0: every "
                    "sequence; the paper's rows always use every sequence")
    backend: str = param("auto", flag="--graph-backend", choices=GRAPH_BACKENDS,
                         help="'dense': W+, W-, W, T and T^H as n x n arrays (every pair's assignment, a dense "
                              "matrix power); 'sparse': W+ and W- only on candidate pairs, sparse W and T, walks "
                              "drawn from sparse products of T for the sampled anchors only (same triplet "
                              "distribution); 'auto': dense up to --dense-max-sequences sequences, sparse above")
    dense_max_sequences: int = param(DENSE_MAX_SEQUENCES, type=positive_int,
                                     help="the largest graph that --graph-backend auto builds densely")
    candidates: str = param("shared-cluster", choices=CANDIDATE_SOURCES,
                            help="candidate pairs of the sparse graph: pairs sharing a global cluster (W+ > 0, "
                                 "from the sparse product of the cluster histograms) or each sequence's "
                                 "--max-candidates nearest neighbours by its mean feature (scikit-learn); W is 0 "
                                 "wherever W+ is, so 'shared-cluster' without a limit loses no edge")
    max_candidates: int = param(64, type=non_negative_int,
                                help="candidate pairs per sequence on the sparse path: its top m by W+ (or m "
                                     "nearest neighbours), kept symmetric; 0: every pair sharing a cluster (the "
                                     "sparse W then equals the dense one); 64 is 8x the auto lambda's target degree")


@dataclass
class PartitionParams:
    """The sequence-level partition behind the default labels (services.grapher.partition)."""

    n_neighbors: int = param(10, type=positive_int,
                             help="k of the self-tuning kNN affinity between sequences (capped at n_sequences - 1); "
                                  "10 is about the smallest category's size in sequences on our benchmarks (8 on "
                                  "fruits360, 15 on the turntable): a neighbourhood must stay mostly inside one "
                                  "category, and below ~7 the kNN graph falls apart into instances")
    graph_weight: float = param(0.0, help="beta in A = A_knn + beta W / max(W); 0: the kNN affinity alone (the "
                                          "graph already shaped Gamma; adding it moved ACC by under a point)")
    mid_level_weight: float = param(
        1.0, type=non_negative_float,
        help="weight of the mid-level columns (the featurizer's pooled stage-4 map, common.descriptors) beside "
             "Gamma (or Phi) in the partition, each part centred and scaled to unit mean squared norm; 0: Gamma "
             "alone. 1 on the development sets (0.5 and 1.5 were worse on fruits360; README, \"Mid-level features "
             "in the sequence partition\")")
    shape_weight: float = param(
        0.5, type=non_negative_float,
        help="weight of the depth-shape columns (the logs of the mask's three principal extents and its D2 "
             "distance histogram, from its back-projected depth; services.segmenter.shape) beside Gamma and the "
             "mid-level columns in the partition, scaled the same way; masks without depth take their "
             "sequence's (or all masks') mean, and data without depth are partitioned as before; 0: off. 0.5 "
             "on the synthetic turntables and kept on the tabletop, which it was not chosen on; no real data set "
             "here has depth (README, \"Depth-shape columns in the partition\")")
    n_init: int = param(10, type=positive_int, help="k-means restarts on the spectral embedding")
    dense_partition_max_sequences: int = param(
        PARTITION_DENSE_MAX_SEQUENCES, type=positive_int,
        help="up to this many sequences the kNN affinity is a dense n x n array with a full eigendecomposition (bit "
             "for bit the README's results); above, a sparse kNN graph from an exact neighbour search and its K "
             "leading eigenvectors only (scipy lobpcg), so no n x n array")
