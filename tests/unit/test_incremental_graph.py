"""The live grapher's incremental graph, tracker and trainer logic, without any Zenoh."""
import dataclasses

import numpy as np
import pytest

from common.descriptors import SHAPE_COLUMNS
from common.journal import Journal, JournalRecord
from common.store import FeatureStore
from common.streams import FrameGaps, SourceGaps
from common.types import Segment, Triplets
from common.wire import FeatureBatch, TripletBatch, decode_triplets, encode_triplets
from services.grapher.builder import GraphParams, build_graph
from services.grapher.graph import (auto_lambda_sparse, cluster_histograms, combine_sparse, shared_cluster_counts,
                                    sparse_pair_graph, viewpoint_distance)
from services.grapher.incremental import IncrementalGraph
from services.grapher.labels import label_masks
from services.grapher.queries import parse_parameters, select_rows
from services.recorder.pacing import Pacer, parse_rate
from services.tracker.live import LiveTracker, LiveTrackParams
from services.trainer.live import LiveTrainer, load_projection
from services.trainer.projection import TrainingInterrupted, TrainParams, embed, train_projection

PARAMS = GraphParams(n_global_clusters=12, n_viewpoints=3)


def sequences(n=24, d=8, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        category = i % 3
        masks = int(rng.integers(2, 8))
        out.append((f"v{i // 4}/{i % 4}", "cam0", f"v{i // 4}",
                    (rng.normal(size=(masks, d)) + 4 * category).astype(np.float32)))
    return out


def incremental(items, batch=5, refit_growth=10.0):
    graph = IncrementalGraph(PARAMS, refit_growth=refit_growth, seed=0)
    for start in range(0, len(items), batch):
        graph.add(items[start:start + batch])
    return graph


def test_new_rows_and_columns_equal_a_full_rebuild_on_the_same_clusters():
    # a large refit_growth: the clusters of the first batch stay, later masks are assigned to them
    graph = incremental(sequences())
    assert graph.refits == 1 and graph.n_sequences == 24
    n, k = graph.n_sequences, int(graph.cluster_ids.max()) + 1
    histograms = cluster_histograms(graph.cluster_ids, graph.mask_sequence, n, k)
    assert np.allclose(graph.similarity, shared_cluster_counts(histograms, PARAMS.plus_normalization))
    full_distance = viewpoint_distance(graph.viewpoints, PARAMS.minus_reduction)
    assert np.allclose(graph.distance, full_distance, atol=1e-5)


def test_after_a_refit_w_plus_and_the_walk_equal_the_offline_builder():
    graph = incremental(sequences())
    graph.refit()
    offline = build_graph(graph.features, graph.mask_sequence, PARAMS, seed=0)
    assert np.allclose(graph.similarity, offline.similarity)
    # W- differs only through the seeded viewpoint k-means, which runs on another batch of sequences offline
    ours = graph.graph()
    assert ours.walk.shape == offline.walk.shape and np.allclose(ours.walk.sum(axis=1), 1.0)


def test_refits_happen_as_the_masks_grow():
    graph = incremental(sequences(), refit_growth=0.5)
    assert graph.refits >= 3
    assert len(graph.cluster_ids) == graph.n_masks


def test_known_sequences_are_skipped_and_bad_features_refused():
    items = sequences(6)
    graph = incremental(items)
    assert graph.add(items[:2]) == 0 and graph.n_sequences == 6
    with pytest.raises(ValueError, match="dimensions"):
        graph.add([("new", "cam0", "v9", np.zeros((3, 5), np.float32))])
    bad = np.ones((2, 8), np.float32)
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        graph.add([("nan", "cam0", "v9", bad)])


def test_triplets_address_masks_within_their_sequences():
    graph = incremental(sequences())
    seq, masks = graph.sample_triplets(300, seed=3)
    offsets = graph.mask_offsets(masks.anchor)
    assert np.array_equal(offsets[:, 0], seq.anchor)
    assert np.all(offsets[:, 1] < graph.mask_counts[offsets[:, 0]])
    again, _ = graph.sample_triplets(300, seed=3)
    assert np.array_equal(again.positive, seq.positive)


def test_partial_tracks_give_no_anchor_or_positive_unless_the_share_is_zero():
    graph = incremental(sequences())   # 2 to 7 masks per sequence
    partial = graph.mask_counts < PARAMS.partial_track_share * np.median(graph.mask_counts)
    assert partial.any()
    seq, masks = graph.sample_triplets(2000, seed=1)
    assert not partial[seq.anchor].any() and not partial[seq.positive].any() and partial[seq.negative].any()
    assert np.array_equal(graph.mask_sequence[masks.anchor], seq.anchor)
    every = IncrementalGraph(dataclasses.replace(PARAMS, partial_track_share=0.0), refit_growth=10.0, seed=0)
    for start in range(0, 24, 5):
        every.add(sequences()[start:start + 5])
    seq, _ = every.sample_triplets(2000, seed=1)
    assert partial[seq.anchor].any() and len(seq.anchor) == 2000


def test_labels_keep_their_ids_across_refreshes():
    graph = incremental(sequences())
    first = graph.relabel(graph.features, 3, seed=0).sequence_labels.copy()
    # a different seed may permute the clusters; the renaming must undo that
    second = graph.relabel(graph.features, 3, seed=5).sequence_labels
    assert np.array_equal(first, second)
    assert len(graph.labels.mask_labels) == graph.n_masks


def test_persistence_round_trip(tmp_path):
    items = sequences()
    graph = incremental(items[:20])
    graph.relabel(graph.features, 3, seed=0)
    graph.save(str(tmp_path / "g.npz"), {"positions": {"a/1": 4}})
    back, extra = IncrementalGraph.load(str(tmp_path / "g.npz"))
    assert extra == {"positions": {"a/1": 4}}
    assert back.sequence_ids == graph.sequence_ids and np.array_equal(back.distance, graph.distance)
    assert np.array_equal(back.labels.sequence_labels, graph.labels.sequence_labels)
    graph.add(items[20:])
    back.add(items[20:])
    assert np.allclose(back.similarity, graph.similarity) and np.allclose(back.distance, graph.distance)


def test_label_query_parameters():
    from common.wire import LabelTable
    table = LabelTable(1, 0.0, 2, ["a", "b", "c"], ["c0", "c1", "c0"], ["v", "w", "v"], np.array([1, 0, 1]),
                       np.array([1, 1, 1]), None, 3)
    filters, masks = parse_parameters({"camera": "c0", "category": "1|0"})
    assert list(select_rows(table, filters)) == [0, 2] and not masks
    assert list(select_rows(table, parse_parameters({"sequence": "b"})[0])) == [1]
    with pytest.raises(ValueError, match="unknown"):
        parse_parameters({"colour": "red"})
    with pytest.raises(ValueError, match="integer"):
        parse_parameters({"category": "x"})


def batch(video, index, boxes, dim=4, camera="cam0"):
    segs = [Segment(video, index, b, np.ones((b[3] - b[1], b[2] - b[0]), bool)) for b in boxes]
    return FeatureBatch(camera, video, index, 0, "test", segs, np.full((len(boxes), dim), index, np.float32))


def test_live_tracker_closes_on_new_video_end_marker_and_idle():
    tracker = LiveTracker(LiveTrackParams(min_sequence_length=2, idle_s=10.0, end_grace_s=1.0))
    for i in range(3):
        ids, closed = tracker.update(batch("a", i, [(0, 0, 10, 10), (50, 50, 60, 60)]), now=i)
        assert closed == [] and ids == ["cam0/a/0", "cam0/a/1"]
    _, closed = tracker.update(batch("b", 0, [(0, 0, 10, 10)]), now=3)     # new video on the camera
    assert sorted(c.sequence.sequence_id for c in closed) == ["cam0/a/0", "cam0/a/1"]
    assert closed[0].sequence.video_id == "a"
    assert closed[0].features.shape == (3, 4) and np.array_equal(closed[0].features[:, 0], [0, 1, 2])
    assert tracker.end_video("cam0", "b", 1, 3, now=3.5) == []
    _, closed = tracker.update(batch("b", 1, [(0, 0, 10, 10)]), now=4)     # its announced last frame
    assert [c.sequence.sequence_id for c in closed] == ["cam0/b/0"]
    assert tracker.frames_lost == 1      # the recorder sent three frames of b, two arrived
    tracker.update(batch("c", 0, [(0, 0, 10, 10)], camera="cam1"), now=5)
    tracker.update(batch("c", 1, [(0, 0, 10, 10)], camera="cam1"), now=6)
    assert tracker.expire(now=10) == [] and len(tracker.expire(now=16.5)) == 1


def test_live_tracker_refuses_replays_and_renames_late_joins():
    tracker = LiveTracker(LiveTrackParams(min_sequence_length=1), run_tag="r9")
    tracker.update(batch("a", 0, [(0, 0, 10, 10)]), now=0)
    with pytest.raises(ValueError, match="after frame"):
        tracker.update(batch("a", 0, [(0, 0, 10, 10)]), now=1)
    ids, _ = tracker.update(batch("late", 7, [(0, 0, 10, 10)], camera="cam1"), now=1)
    assert ids == ["cam1/late/r9-0"]
    closed = tracker.end_video("cam1", "late", 7, 8, now=2)
    assert [c.sequence.sequence_id for c in closed] == ["cam1/late/r9-0"]
    with pytest.raises(ValueError, match="ended"):
        tracker.update(batch("late", 8, [(0, 0, 10, 10)], camera="cam1"), now=3)


def test_short_sequences_are_dropped_as_offline():
    tracker = LiveTracker(LiveTrackParams(min_sequence_length=2))
    tracker.update(batch("a", 0, [(0, 0, 10, 10), (50, 50, 60, 60)]), now=0)
    tracker.update(batch("a", 1, [(0, 0, 10, 10)]), now=1)
    closed = tracker.end_video("cam0", "a", 1, 2, now=2)
    assert [c.sequence.sequence_id for c in closed] == ["cam0/a/0"] and tracker.dropped_short == 1


def test_the_same_video_id_on_two_cameras_makes_two_videos():
    tracker = LiveTracker(LiveTrackParams(min_sequence_length=1))
    tracker.update(batch("tb-0000", 0, [(0, 0, 10, 10)]), now=0)
    ids, _ = tracker.update(batch("tb-0000", 0, [(0, 0, 10, 10)], camera="cam1"), now=0)
    assert ids == ["cam1/tb-0000/0"]
    closed = tracker.end_video("cam0", "tb-0000", 0, 1, now=1) + tracker.end_video("cam1", "tb-0000", 0, 1, now=1)
    assert sorted(c.sequence.sequence_id for c in closed) == ["cam0/tb-0000/0", "cam1/tb-0000/0"]


def triplet_batch(batch_id, ids, n=64, seed=0):
    rng = np.random.default_rng(seed)
    pick = lambda: np.stack([rng.integers(0, len(ids), n), np.zeros(n, int)], axis=1)  # noqa: E731
    return TripletBatch(batch_id, seed, len(ids), ids, pick(), pick(), pick(), rng.random(n).astype(np.float32))


def test_live_trainer_checkpoint_resumes_identically(tmp_path):
    params = TrainParams(epochs=1, hidden_dim=16, out_dim=4, batch_size=16)
    items = sequences(8)
    a, b = LiveTrainer(params, epochs_per_batch=2), LiveTrainer(params)
    for trainer in (a, b):
        for sequence_id, _, _, features in items:
            trainer.store.add(sequence_id, features)
    ids = [s for s, *_ in items]
    a.train(triplet_batch("x", ids))
    a.save(str(tmp_path / "ck.pt"))
    b.load(str(tmp_path / "ck.pt"))
    assert b.already_trained("x") and b.version == 1 and b.epochs_per_batch == 2
    va, vb = a.train(triplet_batch("y", ids, seed=1)), b.train(triplet_batch("y", ids, seed=1))
    assert va.version == vb.version == 2
    assert all(np.allclose(va.state[k], vb.state[k]) for k in va.state)
    features = a.store.features
    assert np.allclose(embed(load_projection(va), features), embed(a.model, features), atol=1e-6)


def test_a_stop_during_training_leaves_the_trainer_as_before_the_batch():
    params = TrainParams(epochs=2, hidden_dim=16, out_dim=4, batch_size=16)
    items = sequences(8)
    trainer = LiveTrainer(params)
    for sequence_id, _, _, features in items:
        trainer.store.add(sequence_id, features)
    ids = [s for s, *_ in items]
    first = trainer.train(triplet_batch("x", ids))
    asked = []
    with pytest.raises(TrainingInterrupted):
        trainer.train(triplet_batch("y", ids, seed=1), should_stop=lambda: asked.append(1) or len(asked) > 3)
    assert trainer.version == 1 and trainer.trained_batches == 1 and not trainer.already_trained("y")
    assert all(np.array_equal(first.state[k], trainer.current().state[k]) for k in first.state)
    # the interrupted batch trains whole afterwards, as if the stop had never happened
    again, fresh = trainer.train(triplet_batch("y", ids, seed=1)), LiveTrainer(params)
    for sequence_id, _, _, features in items:
        fresh.store.add(sequence_id, features)
    fresh.train(triplet_batch("x", ids))
    expected = fresh.train(triplet_batch("y", ids, seed=1))
    assert all(np.allclose(again.state[k], expected.state[k]) for k in again.state)


def test_a_fresh_batch_trains_exactly_what_rws_eval_trains():
    params = TrainParams(epochs=2, hidden_dim=16, out_dim=4, batch_size=16, seed=3)
    items = sequences(8)
    trainer = LiveTrainer(params)
    for sequence_id, _, _, features in items:
        trainer.store.add(sequence_id, features)
    ids = [s for s, *_ in items]
    trainer.train(triplet_batch("early", ids, seed=1))          # continued training before the graph settled
    settled = dataclasses.replace(triplet_batch("settled", ids, seed=2), fresh=True)
    version = trainer.train(settled)
    assert version.version == 2 and version.trained_batches == 2
    # offline: a new Gamma from the same features, trained on the same mask triplets with the same seed
    features = trainer.store.features
    rows = [trainer.store.rows(ids, getattr(settled, k)) for k in ("anchor", "positive", "negative")]
    offline, _ = train_projection(features, Triplets(*rows, settled.confidence), params)
    assert np.allclose(embed(load_projection(version), features), embed(offline, features), atol=1e-6)
    # and the wire carries the flag
    assert decode_triplets(encode_triplets(settled)).fresh and not decode_triplets(encode_triplets(
        triplet_batch("plain", ids))).fresh


def test_continued_batches_take_epochs_per_batch_and_a_fresh_one_the_full_epochs():
    params = TrainParams(epochs=3, hidden_dim=16, out_dim=4, batch_size=16, seed=5)
    items = sequences(8)
    trainer = LiveTrainer(params, epochs_per_batch=1)
    for sequence_id, _, _, features in items:
        trainer.store.add(sequence_id, features)
    ids = [s for s, *_ in items]
    early = triplet_batch("early", ids, seed=1)
    version = trainer.train(early)
    features = trainer.store.features
    rows = [trainer.store.rows(ids, getattr(early, k)) for k in ("anchor", "positive", "negative")]
    one_pass, history = train_projection(features, Triplets(*rows, early.confidence),
                                         dataclasses.replace(params, epochs=1))
    assert len(history) == 1
    assert np.allclose(embed(load_projection(version), features), embed(one_pass, features), atol=1e-6)
    with pytest.raises(ValueError, match="epochs_per_batch"):
        LiveTrainer(params, epochs_per_batch=0)


def test_live_trainer_waits_for_unknown_sequences():
    trainer = LiveTrainer(TrainParams(epochs=1, hidden_dim=16, out_dim=4))
    items = sequences(4)
    for sequence_id, _, _, features in items[:3]:
        trainer.store.add(sequence_id, features)
    pending = triplet_batch("z", [s for s, *_ in items])
    assert trainer.missing(pending) == [items[3][0]]
    with pytest.raises(ValueError, match="unknown"):
        trainer.train(pending)
    known = trainer.known_part(pending)
    assert 0 < len(known) < len(pending) and trainer.missing(known) == []


def test_journal_survives_a_torn_record(tmp_path):
    path = tmp_path / "j.bin"
    journal = Journal(path)
    journal.append(JournalRecord("sequences", "src", 1, b"one"))
    journal.append(JournalRecord("sequences", "src", 2, b"two"))
    with open(path, "ab") as f:
        f.write(b"\x00\x00\x00\x09abc")   # a record cut short by a crash
    assert [r.payload for r in journal.replay()] == [b"one", b"two"]
    journal.append(JournalRecord("sequences", "src", 3, b"three"))
    assert [r.sn for r in Journal(path).replay()] == [1, 2, 3]
    journal.clear()
    assert list(Journal(path).replay()) == []


def test_positions_and_gaps():
    gaps = SourceGaps({"p": {"last": 4, "holes": []}})
    gaps.observe("p", 3)
    gaps.observe("p", 8)
    assert gaps.open_holes == 3
    gaps.observe("p", 6)   # a replay arriving after newer samples closes its hole
    assert gaps.open_holes == 2 and SourceGaps(gaps.state()).open_holes == 2
    frames = FrameGaps()
    assert [frames.observe("v", i) for i in (0, 1, 4, 3, 5)] == [0, 0, 2, 0, 0] and frames.missing == 2


def test_pacer_windows_and_rates():
    assert parse_rate("12.5") == 12.5 and parse_rate("max") == "max"
    with pytest.raises(ValueError):
        parse_rate("-1")
    pacer = Pacer("max", window=2, stall_s=0.05)
    pacer.wait_to_send(0, 0)
    pacer.wait_to_send(2, 0)          # nothing acknowledged, window 2: frame 2 waits and stalls
    assert pacer.stalls == 1
    pacer.acknowledge(1)
    pacer.wait_to_send(3, 0)
    assert pacer.stalls == 1


def test_the_grapher_settles_on_as_many_triplets_as_rws_eval_trains_on():
    from rws.evaluate import MethodParams
    from services.grapher.service import build_parser
    assert build_parser().parse_args([]).settle_triplets == MethodParams().n_triplets


def test_feature_store_grows_by_sequence_and_finds_rows_by_offset():
    store = FeatureStore()
    assert store.add("a", np.ones((3, 4), np.float32)) and store.add("b", 2 * np.ones((20, 4), np.float32))
    assert not store.add("a", np.zeros((3, 4), np.float32))       # a sequence is stored once
    assert store.n == 23 and len(store) == 2 and store.features.shape == (23, 4)
    assert store.rows(["b", "a"], np.array([[0, 5], [1, 2]])).tolist() == [8, 2]
    with pytest.raises(ValueError, match="beyond the 3 masks"):
        store.rows(["a"], np.array([[0, 3]]))
    with pytest.raises(ValueError, match="dimensions"):
        store.add("c", np.ones((1, 5), np.float32))


SPARSE = dataclasses.replace(PARAMS, backend="sparse", max_candidates=4)


def test_sparse_incremental_pairs_carry_the_full_w_plus_and_w_minus():
    graph = IncrementalGraph(SPARSE, refit_growth=10.0, seed=0)
    items = sequences(40)
    for start in range(0, 40, 5):
        graph.add(items[start:start + 5])
    assert graph.is_sparse and graph.refits == 1 and graph.n_sequences == 40
    n, k = graph.n_sequences, len(graph._centroids)
    full_plus = shared_cluster_counts(cluster_histograms(graph.cluster_ids, graph.mask_sequence, n, k),
                                      PARAMS.plus_normalization)
    full_minus = viewpoint_distance(graph.viewpoints, PARAMS.minus_reduction)
    plus, minus = graph.similarity.toarray(), graph.distance.toarray()
    rows, cols = graph.similarity.nonzero()
    assert np.array_equal(plus[rows, cols], full_plus[rows, cols])
    assert np.allclose(minus[rows, cols], full_minus[rows, cols], atol=1e-4)
    # every sequence that arrived after the first batch has its top 4 partners among the sequences before it
    off = full_plus.copy()
    np.fill_diagonal(off, -1)
    for i in range(5, 40):
        first_of_batch = 5 * (i // 5)
        seen = off[i, :first_of_batch + 5]
        for j in np.lexsort((np.arange(len(seen)), -seen))[:4]:
            assert seen[j] <= 0 or plus[i, j] > 0
    seq, masks = graph.sample_triplets(500, seed=3)
    assert np.all(seq.negative != seq.anchor) and np.array_equal(graph.mask_sequence[masks.anchor], seq.anchor)


def test_sparse_incremental_after_a_refit_equals_the_offline_sparse_graph():
    graph = IncrementalGraph(SPARSE, refit_growth=10.0, seed=0)
    items = sequences(40)
    for start in range(0, 40, 5):
        graph.add(items[start:start + 5])
    graph.refit()
    offline = build_graph(graph.features, graph.mask_sequence, SPARSE, seed=0)
    assert offline.sparse
    ours = graph.similarity
    assert (ours != offline.similarity).nnz == 0 and np.array_equal(ours.indices, offline.similarity.indices)


def test_the_live_graph_turns_sparse_past_the_threshold_and_survives_a_restart(tmp_path):
    params = dataclasses.replace(PARAMS, dense_max_sequences=12, max_candidates=0)
    graph = IncrementalGraph(params, refit_growth=10.0, seed=0)
    items = sequences(30)
    graph.add(items[:10])
    assert not graph.is_sparse
    dense_minus = graph.distance.copy()
    graph.add(items[10:15])
    assert graph.is_sparse and graph.refits == 1
    # W- of the old pairs is carried over from the dense matrix; with no limit the pairs are all W+ > 0 pairs
    minus = graph.distance.toarray()
    rows, cols = graph.distance.nonzero()
    old = (rows < 10) & (cols < 10)
    assert np.array_equal(minus[rows[old], cols[old]], dense_minus[rows[old], cols[old]])
    n, k = graph.n_sequences, len(graph._centroids)
    full_plus = shared_cluster_counts(cluster_histograms(graph.cluster_ids, graph.mask_sequence, n, k),
                                      params.plus_normalization)
    np.fill_diagonal(full_plus, 0)
    assert np.array_equal(graph.similarity.toarray(), full_plus)
    graph.save(str(tmp_path / "g.npz"))
    back, _ = IncrementalGraph.load(str(tmp_path / "g.npz"))
    assert back.is_sparse and (back.similarity != graph.similarity).nnz == 0
    graph.add(items[15:])
    back.add(items[15:])
    assert (back.similarity != graph.similarity).nnz == 0 and (back.distance != graph.distance).nnz == 0
    seq, _ = back.sample_triplets(200, seed=1)
    again, _ = graph.sample_triplets(200, seed=1)
    assert np.array_equal(seq.positive, again.positive) and np.array_equal(seq.negative, again.negative)


def test_the_kept_sparse_graph_equals_one_formed_from_every_pair_after_each_add():
    graph = IncrementalGraph(SPARSE, refit_growth=10.0, seed=0)
    items = sequences(60)
    graph.add(items[:20])
    assert graph.is_sparse
    for start in (20, 23, 24, 40):   # batches of 3, 1, 16 and 20 sequences, the graph formed after each
        graph.add(items[start:{20: 23, 23: 24, 24: 40, 40: 60}[start]])
        kept = graph.graph()
        pairs = graph._pairs
        plus, minus = sparse_pair_graph(pairs.rows.view, pairs.cols.view, pairs.plus.view, pairs.minus.view,
                                        graph.n_sequences)
        for got, want in ((kept.similarity, plus), (kept.distance, minus)):
            assert np.array_equal(got.indptr, want.indptr) and np.array_equal(got.indices, want.indices)
            assert np.array_equal(got.data, want.data)
        assert kept.lam == auto_lambda_sparse(plus, minus, SPARSE.target_degree)
        assert (kept.weights != combine_sparse(plus, minus, kept.lam)).nnz == 0


def test_mid_level_columns_are_kept_beside_the_graph_and_read_by_the_partition(tmp_path):
    items = sequences()
    rng = np.random.default_rng(4)
    mids = [rng.normal(size=(len(f), 3)).astype(np.float32) for *_, f in items]
    with_mid = [(*item, mid) for item, mid in zip(items, mids)]
    graph, plain = incremental(with_mid), incremental(items)
    # the graph is Phi's alone: the same as without the mid-level columns
    assert graph.dim == 8 and np.array_equal(graph.similarity, plain.similarity)
    assert np.array_equal(graph.distance, plain.distance) and plain.mid_level.shape == (plain.n_masks, 0)
    np.testing.assert_array_equal(graph.mid_level, np.concatenate(mids))
    assert np.array_equal(graph.label_inputs().mid_level, graph.mid_level)
    # the labels are the offline seam's on the embeddings joined with those columns
    labels = graph.relabel(graph.features, 3, seed=0).mask_labels
    expected = label_masks(graph.features, graph.mask_sequence, 3, 0, mid_level=np.concatenate(mids))
    assert _same_partition(labels, expected)
    # a sequence with other mid-level columns (or none, once the graph has some) is refused
    sid, cam, vid, f = sequences(1, seed=9)[0]
    with pytest.raises(ValueError, match="mid-level columns"):
        graph.add([("new", cam, vid, f, np.zeros((len(f), 2), np.float32))])
    with pytest.raises(ValueError, match="mid-level columns"):
        graph.add([("new", cam, vid, f)])
    with pytest.raises(ValueError, match="NaN"):
        graph.add([("new", cam, vid, f, np.full((len(f), 3), np.nan, np.float32))])
    # persisted with the rest; a state written before them (version 2, no such array) reads as none
    graph.save(str(tmp_path / "g.npz"))
    back, _ = IncrementalGraph.load(str(tmp_path / "g.npz"))
    np.testing.assert_array_equal(back.mid_level, graph.mid_level)
    with np.load(str(tmp_path / "g.npz")) as z:
        old = {k: z[k] for k in z.files if k != "mid_level"}
    np.savez(str(tmp_path / "old.npz"), **old)
    assert IncrementalGraph.load(str(tmp_path / "old.npz"))[0].mid_level.shape == (graph.n_masks, 0)


def _same_partition(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return all(len(set(b[a == v])) == 1 for v in set(a)) and len(set(a)) == len(set(b))


def test_depth_shape_columns_are_kept_for_the_partition_and_zero_where_none_came_with_them(tmp_path):
    items = sequences()
    rng = np.random.default_rng(5)
    mids = [rng.normal(size=(len(f), 3)).astype(np.float32) for *_, f in items]
    shapes = []
    for i, (*_, f) in enumerate(items):
        columns = np.zeros((len(f), SHAPE_COLUMNS), np.float32)
        without = i < 5 or i % 3 == 0              # the first batch and every third sequence came without depth
        columns[:, 0] = 1
        columns[:, 1:] = rng.normal(size=(len(f), SHAPE_COLUMNS - 1))
        shapes.append(None if without else columns)
    graph = incremental([(*item, mid, shape) for item, mid, shape in zip(items, mids, shapes)])
    plain = incremental([(*item, mid) for item, mid in zip(items, mids)])
    expected = np.concatenate([np.zeros((len(f), SHAPE_COLUMNS), np.float32) if s is None else s
                               for (*_, f), s in zip(items, shapes)])
    np.testing.assert_array_equal(graph.shape, expected)
    assert plain.shape.shape == (plain.n_masks, 0)                 # none came: none kept
    assert np.array_equal(graph.similarity, plain.similarity)      # the graph is Phi's: shape is not in it
    np.testing.assert_array_equal(graph.label_inputs().shape, expected)
    labels = graph.relabel(graph.features, 3, seed=0).mask_labels
    want = label_masks(graph.features, graph.mask_sequence, 3, 0, mid_level=graph.mid_level, shape=expected)
    assert _same_partition(labels, want)
    sid, cam, vid, f = sequences(1, seed=9)[0]
    bad = np.zeros((len(f), SHAPE_COLUMNS), np.float32)
    bad[0, 0] = 0.5
    for wrong, match in ((bad, "flag"), (bad[:, :5], "depth-shape columns for")):
        with pytest.raises(ValueError, match=match):
            graph.add([("new", cam, vid, f, np.zeros((len(f), 3), np.float32), wrong)])
    graph.save(str(tmp_path / "g.npz"))
    np.testing.assert_array_equal(IncrementalGraph.load(str(tmp_path / "g.npz"))[0].shape, expected)
    with np.load(str(tmp_path / "g.npz")) as z:     # a state from before them (version 4) reads as undescribed
        np.savez(str(tmp_path / "old.npz"), **{k: z[k] for k in z.files if k != "shape"})
    assert IncrementalGraph.load(str(tmp_path / "old.npz"))[0].shape.shape == (graph.n_masks, 0)
    plain.save(str(tmp_path / "plain.npz"))
    assert IncrementalGraph.load(str(tmp_path / "plain.npz"))[0].shape.shape == (plain.n_masks, 0)
