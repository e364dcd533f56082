"""Bodies: similarity, diversity selection, graph typing (edge tables on hand-made bodies)."""
import random

import numpy as np
import pytest

from hmlib import morphology as M

# A hand-made body (row 0 = top):
#   . 3 . . .
#   1 2 4 . .
#   . 0 . . .      (all else empty)
BODY = np.zeros((5, 5), dtype=np.int64)
BODY[0, 1] = 3
BODY[1, 0], BODY[1, 1], BODY[1, 2] = 1, 2, 4
UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3


def test_similarity_counts_equal_cells_including_empty():
    a = np.zeros((5, 5), int)
    b = a.copy()
    assert M.similarity(a, b) == 1.0
    b[0, :3] = 1
    assert M.similarity(a, b) == pytest.approx(22 / 25)
    with pytest.raises(ValueError):
        M.similarity(a, np.zeros((4, 5)))


def test_similarity_matrix_matches_pairwise():
    rng = random.Random(1)
    bodies = [M.sample_body(rng) for _ in range(6)]
    s = M.similarity_matrix(bodies)
    for i in range(6):
        for j in range(6):
            assert s[i, j] == pytest.approx(M.similarity(bodies[i], bodies[j]))


def test_select_diverse_greedy_respects_threshold_and_order():
    rng = random.Random(2)
    bodies = [M.sample_body(rng) for _ in range(40)]
    bodies.insert(3, bodies[0].copy())  # an exact duplicate must be dropped
    kept = M.select_diverse(bodies, k=10, threshold=0.7)
    assert 0 in kept and 3 not in kept and len(kept) <= 10
    s = M.similarity_matrix([bodies[i] for i in kept])
    assert (s[~np.eye(len(kept), dtype=bool)] < 0.7).all()
    # greedy in the given order: the first body is always kept, reversing changes the choice
    rev = M.select_diverse(bodies, threshold=0.7, order=range(len(bodies) - 1, -1, -1))
    assert rev[0] == len(bodies) - 1
    with pytest.raises(ValueError):
        M.select_diverse(bodies, threshold=0.0)
    with pytest.raises(ValueError):
        M.select_diverse(bodies, order=[99])


def test_graph_default_convention_empties_are_sources_never_targets():
    g = M.body_graph(BODY)
    assert g.types.tolist() == BODY.reshape(-1).tolist()
    assert not g.targets[0] and g.targets[1] and g.sources[0]
    assert not g.adj[0].any()                  # an empty cell receives nothing
    assert g.adj[1, 0] and g.adj[1, 2] and g.adj[1, 6]   # cell 1 (h-act) hears empty 0, 2 and soft 6
    assert not g.adj[1, 5]                     # diagonal: not a 4-neighbour
    assert not g.adj[1, 1]                     # no self loops
    assert g.adj.sum() == 3 + 3 + 4 + 4        # in-grid neighbours of cells 1 (top row), 5 (left col), 6, 7
    # cell 5 (row 1, col 0) has only 3 neighbours in the grid
    assert g.adj[5].sum() == 3


def test_edge_tables_d_n_nd_on_hand_made_body():
    g = M.body_graph(BODY)
    # cell 6 = soft (row 1, col 1): up 1 (h-act), down 11 (empty), left 5 (rigid), right 7 (v-act)
    assert g.edge_d[6, 1] == UP and g.edge_d[6, 11] == DOWN
    assert g.edge_d[6, 5] == LEFT and g.edge_d[6, 7] == RIGHT
    # N id = src * 4 + (tgt - 1); tgt soft = 2
    assert g.edge_n[6, 1] == 3 * 4 + 1
    assert g.edge_n[6, 11] == 0 * 4 + 1
    assert g.edge_n[6, 5] == 1 * 4 + 1
    assert g.edge_n[6, 7] == 4 * 4 + 1
    # ND id = dir * 20 + N id
    assert g.edge_nd[6, 7] == RIGHT * 20 + 17
    assert g.edge_nd[6, 1] == UP * 20 + 13
    # no edge -> -1 in every table, consistently with adj
    for table in (g.edge_n, g.edge_d, g.edge_nd):
        assert ((table >= 0) == g.adj).all()
    assert M.n_edge_types("n") == 20 and M.n_edge_types("d") == 4 and M.n_edge_types("nd") == 80
    assert M.n_edge_types("d", 8) == 8 and M.n_edge_types("nd", 8) == 160
    # every N type that occurs has a non-empty target
    assert (g.edge_n[g.adj] % 4 + 1 == g.types[np.nonzero(g.adj)[0]]).all()


def test_original_convention_is_the_reverse():
    g = M.body_graph(BODY, convention="empty-target")
    assert g.targets.all()
    assert g.adj[0, 1] and g.adj[0, 5]         # the empty cell 0 receives from voxels 1 and 5
    assert not g.adj[1, 0]                     # but never sends
    # original numbering: 5 * (src - 1) + tgt
    assert g.edge_n[0, 1] == 5 * (3 - 1) + 0
    assert g.edge_n[6, 7] == 5 * (4 - 1) + 2
    assert M.n_edge_types("n", convention="empty-target") == 20


def test_eight_neighbourhood_adds_diagonals():
    g = M.body_graph(BODY, neighbourhood=8)
    assert g.adj[1, 5] and g.edge_d[1, 5] == 6   # rigid 5 is down-left of cell 1
    assert g.adj[6, 0] and g.edge_d[6, 0] == 4   # empty 0 is up-left of cell 6
    assert g.adj[5].sum() == 5


def test_hop_distances_chain():
    body = np.zeros((5, 5), int)
    body[2, :] = [3, 2, 2, 2, 4]
    g = M.body_graph(body)
    d = M.hop_distances(g)
    assert [d[10, j] for j in range(10, 15)] == [0, 1, 2, 3, 4]
    assert d[10, 5] == 1 and d[10, 6] == 2 and d[10, 0] > 100  # 6 -> 11 -> 10; 0 is never heard


def test_graph_options_are_checked():
    with pytest.raises(ValueError, match="neighbourhood"):
        M.body_graph(BODY, neighbourhood=6)
    with pytest.raises(ValueError, match="convention"):
        M.body_graph(BODY, convention="nope")
    with pytest.raises(ValueError, match="kind"):
        M.edge_type_space("x")
    with pytest.raises(ValueError):
        M.body_graph(np.zeros((5, 5), int))


def test_sample_body_is_valid_and_seeded():
    a = [M.sample_body(random.Random(7)) for _ in range(2)]
    assert (a[0] == a[1]).all()
    assert M.validate_body(a[0]).shape == (5, 5)
