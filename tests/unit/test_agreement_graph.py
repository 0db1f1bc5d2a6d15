"""Ours' graph on what Phi and the mid-level columns agree on (GraphParams.columns "agreement"), offline and live."""
import dataclasses
import json

import numpy as np
from scipy import sparse

from services.grapher.builder import GraphParams, SequenceGraph, agreement_graph, build_graph, ours_graph
from services.grapher.graph import SparseWalk, sparse_transition_matrix, transition_matrix
from services.grapher.incremental import AGREEMENT_PREFIX, IncrementalGraph

PARAMS = GraphParams(n_global_clusters=12, n_viewpoints=3)


def _dense(weights, horizon=1):
    weights = np.asarray(weights, dtype=np.float64)
    return SequenceGraph(weights, weights, weights, np.linalg.matrix_power(transition_matrix(weights), horizon), 1.0)


def _sparse(weights, horizon=1):
    weights = sparse.csr_matrix(np.asarray(weights, dtype=np.float64))
    return SequenceGraph(weights, weights, weights, SparseWalk(sparse_transition_matrix(weights), horizon), 1.0)


def _symmetric(edges, n=4):
    w = np.zeros((n, n))
    for (i, j), value in edges.items():
        w[i, j] = w[j, i] = value
    return w


PHI_W = _symmetric({(0, 1): 4.0, (1, 2): 1.0, (2, 3): 9.0})
MID_W = _symmetric({(0, 1): 1.0, (2, 3): 4.0, (0, 3): 2.0})


def test_an_edge_stays_only_where_both_graphs_have_it_with_the_geometric_mean_of_its_weights():
    joined = agreement_graph(_dense(PHI_W), _dense(MID_W), horizon=1)
    # by hand: sqrt(4 * 1) = 2 on (0, 1), sqrt(9 * 4) = 6 on (2, 3); (1, 2) is phi's only, (0, 3) mid's only
    np.testing.assert_allclose(joined.weights, _symmetric({(0, 1): 2.0, (2, 3): 6.0}))
    # so a one-step walk from 1 can only go to 0, and from 3 only to 2
    np.testing.assert_allclose(joined.walk[1], [1, 0, 0, 0])
    np.testing.assert_allclose(joined.walk[3], [0, 0, 1, 0])
    assert joined.lam == 1.0 and joined.similarity is not None


def test_the_sparse_agreement_equals_the_dense_one():
    dense = agreement_graph(_dense(PHI_W, 3), _dense(MID_W, 3), horizon=3)
    thin = agreement_graph(_sparse(PHI_W, 3), _sparse(MID_W, 3), horizon=3)
    assert thin.sparse and thin.weights.nnz == 4   # (0, 1) and (2, 3), both ways: no stored zero
    np.testing.assert_allclose(thin.weights.toarray(), dense.weights)
    np.testing.assert_allclose(thin.walk.rows(np.arange(4)).toarray(), dense.walk, atol=1e-12)


def test_graphs_over_different_sequences_are_refused():
    try:
        agreement_graph(_dense(PHI_W), _dense(np.zeros((3, 3))), horizon=1)
    except ValueError as exc:
        assert "differ" in str(exc)
    else:
        raise AssertionError("graphs of 4 and 3 sequences were joined")


def _masks(n=24, d=8, m=5, seed=0):
    """Masks of n sequences in 3 categories: Phi (d columns) and mid-level columns (m), both by category."""
    rng = np.random.default_rng(seed)
    lengths = rng.integers(2, 8, size=n)
    index = np.repeat(np.arange(n), lengths)
    category = index % 3
    phi = (rng.normal(size=(len(index), d)) + 4 * category[:, None]).astype(np.float32)
    mid = (rng.normal(size=(len(index), m)) + 3 * category[:, None]).astype(np.float32)
    return phi, mid, index


def test_ours_graph_is_the_paper_graph_on_phi_or_without_mid_level_columns_and_else_the_agreement():
    phi, mid, index = _masks()
    paper = build_graph(phi, index, PARAMS, seed=0)
    assert ours_graph(paper, mid, index, dataclasses.replace(PARAMS, columns="phi")) is paper
    assert ours_graph(paper, mid[:, :0], index, PARAMS) is paper
    joined = ours_graph(paper, mid, index, PARAMS, seed=0)
    expected = np.sqrt(paper.weights * build_graph(mid, index, PARAMS, seed=0).weights)
    np.testing.assert_allclose(joined.weights, expected)
    # every edge of the agreement is an edge of both graphs
    assert np.all(paper.weights[joined.weights > 0] > 0)


def _items(phi, mid, index):
    return [(f"v{s // 4}/{s % 4}", "cam0", f"v{s // 4}", phi[index == s], mid[index == s])
            for s in range(int(index.max()) + 1)]


def test_the_live_agreement_equals_the_offline_one_and_survives_a_restart(tmp_path):
    phi, mid, index = _masks()
    live = IncrementalGraph(PARAMS, refit_growth=10.0, seed=0)
    live.add(_items(phi, mid, index))   # one batch: its clusters and viewpoints are the offline ones
    offline = ours_graph(build_graph(phi, index, PARAMS, seed=0), mid, index, PARAMS, seed=0)
    np.testing.assert_allclose(live.graph().weights, offline.weights)
    # without the mid-level columns the live graph is Phi's alone
    plain = IncrementalGraph(PARAMS, refit_growth=10.0, seed=0)
    plain.add([item[:4] for item in _items(phi, mid, index)])
    np.testing.assert_allclose(plain.graph().weights, build_graph(phi, index, PARAMS, seed=0).weights)

    path = str(tmp_path / "g.npz")
    live.save(path)
    back, _ = IncrementalGraph.load(path)
    np.testing.assert_array_equal(back.graph().weights, live.graph().weights)
    # a state saved before the mid-level graph (no such arrays): rebuilt from the kept mid-level columns
    with np.load(path) as z:
        old = {k: z[k] for k in z.files if not k.startswith(AGREEMENT_PREFIX)}
    meta = json.loads(str(old.pop("meta")))
    del meta["agreement"]
    np.savez(str(tmp_path / "old.npz"), meta=json.dumps({**meta, "version": 3}), **old)
    rebuilt, _ = IncrementalGraph.load(str(tmp_path / "old.npz"))
    np.testing.assert_allclose(rebuilt.graph().weights, offline.weights)
    # later sequences reach both graphs of the restarted state as of the running one
    more_phi, more_mid, more_index = _masks(6, seed=3)
    extra = [(f"late/{s}", "cam0", "late", more_phi[more_index == s], more_mid[more_index == s]) for s in range(6)]
    live.add(extra)
    back.add(extra)
    assert back.n_sequences == live.n_sequences == 30
    np.testing.assert_array_equal(back.graph().weights, live.graph().weights)
    resumed, _ = back.sample_triplets(300, seed=2)
    running, _ = live.sample_triplets(300, seed=2)
    assert np.array_equal(resumed.positive, running.positive) and np.array_equal(resumed.negative, running.negative)


def test_the_sparse_live_agreement_equals_the_offline_sparse_one():
    params = dataclasses.replace(PARAMS, backend="sparse")
    phi, mid, index = _masks(40)
    live = IncrementalGraph(params, refit_growth=10.0, seed=0)
    live.add(_items(phi, mid, index))
    offline = ours_graph(build_graph(phi, index, params, seed=0), mid, index, params, seed=0)
    assert live.graph().sparse and offline.sparse and offline.weights.nnz > 0
    np.testing.assert_allclose(live.graph().weights.toarray(), offline.weights.toarray())
    # every edge of the agreement is an edge of phi's sparse graph
    paper = build_graph(phi, index, params, seed=0).weights.toarray()
    assert np.all(paper[offline.weights.toarray() > 0] > 0)
