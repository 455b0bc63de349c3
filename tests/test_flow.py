"""Network-flow matching: the Rust DP against networkx's min-cost flow; HOG against scikit-image."""

from __future__ import annotations

import sys
from pathlib import Path

import networkx as nx
import numpy as np
import pytest
from ganloc.evaluation import flow as fl
from ganloc.evaluation import metrics
from ganloc.exceptions import NonFiniteError, ParameterError, ShapeError
from hypothesis import given, settings
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).resolve().parent))
from conftest import load_nordland  # noqa: E402


def naseer_graph(cost: np.ndarray, k: int, w: int) -> nx.DiGraph:
    """The data-association graph of Naseer et al. as an explicit networkx flow network:
    match nodes ("m", i, j) and hidden nodes ("h", i, j), edge cost = cost of the entered
    node, one unit of supply at the source."""
    nq, nd = cost.shape
    g = nx.DiGraph()
    g.add_node("s", demand=-1)
    g.add_node("t", demand=1)

    def into(kind: str, i: int, j: int) -> int:
        return int(cost[i, j]) if kind == "m" else w

    for j in range(nd):
        for kind in "mh":
            g.add_edge("s", (kind, 0, j), weight=into(kind, 0, j), capacity=1)
            g.add_edge((kind, nq - 1, j), "t", weight=0, capacity=1)
    for i in range(nq - 1):
        for j in range(nd):
            for a in "mh":
                for d in range(k + 1):
                    if j + d < nd:
                        for b in "mh":
                            g.add_edge((a, i, j), (b, i + 1, j + d), weight=into(b, i + 1, j + d),
                                       capacity=1)
    return g


def path_of(flow: dict, nq: int) -> list[tuple[str, int, int]]:
    node, out = "s", []
    while node != "t":
        node = next(v for v, f in flow[node].items() if f > 0)
        if node != "t":
            out.append(node)
    assert len(out) == nq
    return out


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 6), st.integers(1, 7), st.integers(0, 3), st.integers(1, 60),
       st.integers(0, 2**31 - 1))
def test_dp_equals_networkx_min_cost_flow(nq: int, nd: int, k: int, w: int, seed: int) -> None:
    cost = np.random.default_rng(seed).integers(1, 60, (nq, nd)).astype(np.float32)
    g = naseer_graph(cost, k, w)
    flow_cost, flow = nx.network_simplex(g)
    m = fl.flow_match(cost, fan_out=k, hidden_cost=float(w))
    assert m.total_cost == flow_cost
    # Our path is feasible and costs exactly the optimum.
    steps = np.diff(m.position)
    assert ((steps >= 0) & (steps <= k)).all()
    assert m.node_cost.sum() == flow_cost
    assert np.array_equal(m.matched, cost[np.arange(nq), m.position] <= w)
    # networkx's optimal path has the same cost when re-scored our way.
    p = path_of(flow, nq)
    assert sum(int(cost[i, j]) if kind == "m" else w for kind, i, j in p) == flow_cost


def test_unique_optimum_gives_the_networkx_path() -> None:
    rng = np.random.default_rng(4)
    for _ in range(10):
        cost = rng.permutation(5 * 8).reshape(5, 8).astype(np.float32) * 7 + 1
        cost = cost.astype(np.float32)
        w = 150
        g = naseer_graph(cost, 2, w)
        fc, flow = nx.network_simplex(g)
        m = fl.flow_match(cost, fan_out=2, hidden_cost=float(w))
        p = path_of(flow, 5)
        # With distinct costs, equal totals for different paths are still possible; compare
        # the path only when networkx's optimum is unique among all paths (brute force).
        paths = list(_all_paths(cost, 2, w))
        best = min(c for c, _ in paths)
        winners = [pp for c, pp in paths if c == best]
        assert m.total_cost == fc == best
        if len(winners) == 1:
            assert [j for _, _, j in p] == m.position.tolist() == winners[0]


def _all_paths(cost: np.ndarray, k: int, w: int):  # type: ignore[no-untyped-def]
    nq, nd = cost.shape

    def rec(i: int, j: int, acc: float, path: list[int]):  # type: ignore[no-untyped-def]
        acc += min(float(cost[i, j]), w)
        if i == nq - 1:
            yield acc, path + [j]
            return
        for d in range(k + 1):
            if j + d < nd:
                yield from rec(i + 1, j + d, acc, path + [j])

    for j in range(nd):
        yield from rec(0, j, 0.0, [])


def test_float_costs_against_networkx_shortest_path(rng: np.random.Generator) -> None:
    """Real-valued costs: compare with networkx's DAG shortest path (Bellman-Ford)."""
    cost = (1 / np.clip(rng.random((6, 9)), 1e-3, 1)).astype(np.float32)
    w = 2.5
    g = nx.DiGraph()
    for j in range(9):
        for kind in "mh":
            c = float(cost[0, j]) if kind == "m" else w
            g.add_edge("s", (kind, 0, j), weight=c)
            g.add_edge((kind, 5, j), "t", weight=0.0)
    for i in range(5):
        for j in range(9):
            for a in "mh":
                for d in range(4):
                    if j + d < 9:
                        for b in "mh":
                            c = float(cost[i + 1, j + d]) if b == "m" else w
                            g.add_edge((a, i, j), (b, i + 1, j + d), weight=c)
    want = nx.shortest_path_length(g, "s", "t", weight="weight", method="bellman-ford")
    m = fl.flow_match(cost, fan_out=3, hidden_cost=w)
    assert m.total_cost == pytest.approx(want, rel=1e-12)


def test_hog_matches_scikit_image(rng: np.random.Generator) -> None:
    from skimage.feature import hog

    imgs = rng.integers(0, 256, (4, 37, 70), dtype=np.uint8)
    got = fl.hog_descriptors(imgs)
    want = np.stack([hog(im.astype(np.float64), orientations=9, pixels_per_cell=(8, 8),
                         cells_per_block=(2, 2), block_norm="L2-Hys") for im in imgs])
    np.testing.assert_allclose(got, want, atol=1e-6)
    g2 = fl.hog_descriptors(imgs.astype(np.float32) / 255, cell=4, block=3, nbins=6)
    w2 = np.stack([hog(im.astype(np.float64), orientations=6, pixels_per_cell=(4, 4),
                       cells_per_block=(3, 3), block_norm="L2-Hys") for im in imgs])
    np.testing.assert_allclose(g2, w2, atol=1e-6)
    assert fl.hog_descriptors(imgs[:, :32, :64]).shape == (4, 756)
    # A flat image has an all-zero descriptor, and its cosine similarity is 0, not NaN.
    flat = fl.hog_descriptors(np.full((1, 32, 64), 9, np.uint8))
    assert (flat == 0).all()
    assert fl.cosine_similarity(flat, got[:, :756]).tolist() == [[0.0] * 4]
    with pytest.raises(ShapeError, match="block"):
        fl.hog_descriptors(np.zeros((1, 8, 8), np.uint8))
    with pytest.raises(ParameterError, match="cell"):
        fl.hog_descriptors(imgs, cell=0)
    with pytest.raises(TypeError, match="images"):
        fl.hog_descriptors(imgs.astype(np.int32))


def test_cosine_and_costs(rng: np.random.Generator) -> None:
    from sklearn.metrics.pairwise import cosine_similarity as sk_cos

    a, b = rng.standard_normal((5, 12)), rng.standard_normal((7, 12))
    np.testing.assert_allclose(fl.cosine_similarity(a, b), sk_cos(a, b), atol=1e-6)
    c = fl.similarity_to_cost(np.array([[1.0, 0.5, 0.0, -0.3]]), eps=0.01)
    np.testing.assert_allclose(c, [[1.0, 2.0, 100.0, 100.0]])
    with pytest.raises(NonFiniteError):
        fl.similarity_to_cost(np.array([[np.nan]]))
    with pytest.raises(ParameterError, match="eps"):
        fl.similarity_to_cost(np.ones((1, 1)), eps=0)
    with pytest.raises(ShapeError):
        fl.cosine_similarity(a, rng.standard_normal((3, 4)))


def test_hidden_cost_estimate_separates_matches(rng: np.random.Generator) -> None:
    cost = rng.uniform(4, 6, (40, 60)).astype(np.float32)
    cost[np.arange(40), np.arange(40) + 10] = rng.uniform(1, 1.5, 40)
    w = fl.estimate_hidden_cost(cost)
    assert 1.5 <= w <= 4
    gt = metrics.gt_from_tolerance(40, 60, 0, query_indices=np.arange(40) + 10)
    wg = fl.estimate_hidden_cost(cost, gt)
    assert 1.5 <= wg <= 4
    m = fl.flow_match(cost, fan_out=2)
    assert m.hidden_cost == pytest.approx(w)
    assert m.matched.all() and np.array_equal(m.position, np.arange(40) + 10)
    with pytest.raises(NonFiniteError):
        fl.estimate_hidden_cost(np.full((2, 2), np.inf))


def test_flow_errors() -> None:
    c = np.ones((3, 4), np.float32)
    with pytest.raises(ParameterError, match="fan_out"):
        fl.flow_match(c, fan_out=256)
    with pytest.raises(TypeError, match="fan_out"):
        fl.flow_match(c, fan_out=1.5)  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="hidden_cost"):
        fl.flow_match(c, hidden_cost=float("nan"))
    with pytest.raises(ParameterError, match="hidden_cost"):
        fl.flow_match(c, hidden_cost="guess")  # type: ignore[arg-type]
    bad = c.copy()
    bad[0, 0] = np.inf
    with pytest.raises(NonFiniteError, match="cost"):
        fl.flow_match(bad, hidden_cost=1.0)
    with pytest.raises(TypeError, match="cost"):
        fl.flow_match(np.ones(3), hidden_cost=1.0)
    with pytest.raises(ShapeError, match="similarity"):
        fl.flow_match(c, hidden_cost=1.0, similarity=np.ones((2, 2)))
    assert fl.flow_match(np.ones((0, 4), np.float32), hidden_cost=1.0).position.shape == (0,)


def test_baseline_into_metrics(rng: np.random.Generator) -> None:
    db = rng.integers(0, 256, (60, 32, 64), dtype=np.uint8)
    q = np.clip(db[10:50].astype(int) + rng.integers(-40, 41, (40, 32, 64)), 0, 255)
    q = q.astype(np.uint8)
    q[15] = rng.integers(0, 256, (32, 64), dtype=np.uint8)   # an unseen place
    m = fl.flow_baseline(q, db, fan_out=3)
    truth = np.arange(40) + 10
    ok = np.arange(40) != 15
    assert np.array_equal(m.position[ok], truth[ok])
    assert not m.matched[15] and m.matched[ok].all() and m.best_index[15] == -1
    gt = metrics.gt_from_tolerance(40, 60, 1, query_indices=truth)
    r = m.evaluate(gt)
    assert r.max_f1 == pytest.approx(2 * 39 / (39 + 40))
    assert m.evaluate(gt, hidden="sweep").max_f1 >= r.max_f1
    idx, conf = m.matches()
    assert np.isfinite(conf).all()
    # Any descriptors: the flattened images themselves.
    m2 = fl.flow_baseline(None, None, descriptors=(q.reshape(40, -1), db.reshape(60, -1)),
                          hidden_cost=10.0)
    assert (m2.position[ok] == truth[ok]).mean() > 0.9


def test_real_nordland_hog_flow(nordland_root: Path) -> None:
    names = [f"images-{10 * i:05d}.png" for i in range(101, 141)]
    s = load_nordland(nordland_root, "summer", names)
    w = load_nordland(nordland_root, "winter", names)
    m = fl.flow_baseline(w, s, fan_out=3)
    assert m.position.shape == (40,) and np.isfinite(m.confidence).all()
    assert np.all(np.diff(m.position) >= 0)
