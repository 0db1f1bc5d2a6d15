"""The compared methods and Table II on feature blobs whose categories are known."""
import numpy as np
import pytest

from dataclasses import replace

from rws.evaluate import (MATCHING_METHODS, METHODS, MaskSet, MethodParams, build_graph, matching_scores, method_labels,
                          run_methods)
from services.grapher.builder import ours_graph
from services.grapher.labels import label_masks
from services.grapher.partition import joint_embedding
from services.trainer.projection import TrainParams

FAST = MethodParams(n_triplets=600, train=TrainParams(epochs=1))


def blob_masks(n_categories=3, instances=2, videos=2, frames=6, dim=16, seed=0) -> MaskSet:
    """Masks with features around a centre per category plus an offset per instance."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(n_categories, dim)) * 4
    rows, feats = [], []
    s = v = 0
    for c in range(n_categories):
        for i in range(instances):
            offset = rng.normal(size=dim)
            for _ in range(videos):
                for f in range(frames):
                    feats.append(centres[c] + offset + 0.3 * rng.normal(size=dim))
                    rows.append((s, v, f, c, c * instances + i + 1))
                s += 1
                v += 1
    t = np.array(rows)
    n = len(t)
    return MaskSet(np.array(feats, np.float32), t[:, 0], t[:, 1], t[:, 2], t[:, 3], t[:, 4],
                   np.zeros((n, 48, 48, 3), np.uint8), [f"s{k}" for k in range(s)], [f"v{k}" for k in range(v)])


def test_run_methods_scores_every_method_over_seeds():
    masks = blob_masks()
    scores, labels, graph = run_methods(masks, 3, seeds=[0, 1], params=FAST)
    assert set(scores) == set(METHODS)
    for method in METHODS:
        for metric in ("acc", "ari", "nmi"):
            summary = scores[method][metric]
            assert len(summary["runs"]) == 2
            assert summary["mean"] == pytest.approx(np.mean(summary["runs"]))
        assert 0 <= scores[method]["acc"]["mean"] <= 100
        assert labels[method].shape == (len(masks.features),)
    # well separated blobs: plain k-means recovers the categories exactly
    assert scores["kmeans"]["acc"]["mean"] == 100.0
    assert graph.weights.shape == (len(masks.sequence_ids),) * 2


def test_seeded_methods_repeat_exactly():
    masks = blob_masks()
    a, _, _ = run_methods(masks, 3, seeds=[3], params=FAST, methods=["rws-weighted"])
    b, _, _ = run_methods(masks, 3, seeds=[3], params=FAST, methods=["rws-weighted"])
    assert a == b


def _trained_after_weighted_and_ours(masks: MaskSet, params: MethodParams, agreement: bool = False) -> set[str]:
    graph = build_graph(masks.features, masks.sequence_index, params.graph, seed=0)
    our_graph = ours_graph(graph, masks.mid_level, masks.sequence_index, params.graph) if agreement else None
    trained: dict = {}
    for method in ("rws-weighted", "rws-sequence-spectral"):
        method_labels(method, masks, graph, graph.with_binary(True, params.graph.horizon), 3, params, 0, trained,
                      our_graph)
    return set(trained)


def test_ours_on_the_agreement_graph_trains_a_gamma_of_its_own():
    whole = blob_masks()
    rng = np.random.default_rng(1)
    mid = (whole.features[:, :4] + rng.normal(size=(len(whole.features), 4))).astype(np.float32)
    with_mid = replace(whole, mid_level=mid)
    assert _trained_after_weighted_and_ours(with_mid, FAST, agreement=True) == {"rws-weighted",
                                                                                 "rws-sequence-spectral"}
    # without mid-level columns ours' graph is the paper's, and the weighted row's Gamma is reused
    assert _trained_after_weighted_and_ours(whole, FAST, agreement=True) == {"rws-weighted"}


def test_ours_by_default_reuses_the_weighted_gamma_only_when_no_partial_track_is_left_out():
    params = FAST                                               # TrainParams' default: no false-negative cancelling
    whole = blob_masks()                                        # every sequence has 6 masks
    assert _trained_after_weighted_and_ours(whole, params) == {"rws-weighted"}
    keep = ~((whole.sequence_index == 0) & (whole.frame_index >= 2))   # sequence 0 keeps 2 of 6: partial
    cut = MaskSet(whole.features[keep], whole.sequence_index[keep], whole.video_index[keep], whole.frame_index[keep],
                  whole.category[keep], whole.instance[keep], whole.thumbnails[keep], whole.sequence_ids,
                  whole.video_ids)
    assert _trained_after_weighted_and_ours(cut, params) == {"rws-weighted", "rws-sequence-spectral"}
    every = replace(params, graph=replace(params.graph, partial_track_share=0.0))
    assert _trained_after_weighted_and_ours(cut, every) == {"rws-weighted"}
    cancelling = replace(params, train=replace(params.train, cancel_false_negatives=True))
    assert _trained_after_weighted_and_ours(whole, cancelling) == {"rws-weighted", "rws-sequence-spectral"}


def test_more_categories_than_sequences_is_a_clear_error():
    masks = blob_masks(n_categories=2, instances=1, videos=2)
    with pytest.raises(ValueError, match="more than the 4 sequences"):
        run_methods(masks, 5, seeds=[0], params=FAST)


def test_matching_scores_are_f_half_in_unit_interval():
    scores = matching_scores(blob_masks())
    assert set(scores) == set(MATCHING_METHODS)
    for method in MATCHING_METHODS:
        assert 0.0 <= scores[method]["f_beta"] <= 1.0
    # sequences of one instance are nearest to each other: viewpoint matching separates categories
    assert scores["viewpoint-matching"]["f_beta"] > 0.9


def test_ours_and_the_feature_partition_read_the_mid_level_columns(tmp_path):
    masks = blob_masks()
    rng = np.random.default_rng(2)
    masks.mid_level = rng.normal(0, 1, (len(masks.features), 4)).astype(np.float32)
    params = MethodParams(n_triplets=2000)
    graph = build_graph(masks.features, masks.sequence_index, params.graph, seed=0)
    binary = graph.with_binary(True, params.graph.horizon)
    # the partition of Phi (or of Gamma, for ours) joined with the mask set's mid-level columns
    got = method_labels("features-sequence-spectral", masks, graph, binary, 3, params, 0)
    np.testing.assert_array_equal(got, label_masks(joint_embedding(masks.features, masks.mid_level),
                                                   masks.sequence_index, 3, 0, partition=params.partition))
    trained = {}
    ours = method_labels("rws-sequence-spectral", masks, graph, binary, 3, params, 0, trained)
    gamma = next(iter(trained.values()))
    np.testing.assert_array_equal(ours, label_masks(joint_embedding(gamma, masks.mid_level), masks.sequence_index,
                                                    3, 0, partition=params.partition))
    # a mask set without mid-level columns has none (m = 0)
    assert blob_masks().mid_level.shape == (len(masks.features), 0)
    # saved and loaded with the masks; a cache file written before them reads as none
    masks.save(str(tmp_path / "m.npz"))
    np.testing.assert_array_equal(MaskSet.load(str(tmp_path / "m.npz")).mid_level, masks.mid_level)
    with np.load(str(tmp_path / "m.npz")) as z:
        np.savez(str(tmp_path / "old.npz"), **{k: z[k] for k in z.files if k != "mid_level"})
    assert MaskSet.load(str(tmp_path / "old.npz")).mid_level.shape == (len(masks.features), 0)
    with pytest.raises(ValueError, match="mid-level rows"):
        replace(masks, mid_level=masks.mid_level[:3])
