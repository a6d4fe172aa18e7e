import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from coalenv import PlatoonConfig
from coalenv.topology import (
    PAPER_NAMES,
    check_mask,
    coalition_labels,
    coalitions,
    links_of,
    masks,
    n_topologies,
    owners,
    paper_name,
    structure_mask,
)

PAPER = PlatoonConfig.paper()


def test_paper_table_of_topologies():
    expect = {
        "Λ0": [(1,), (2,), (3,), (4,)],
        "Λ1": [(1, 2), (3,), (4,)],
        "Λ2": [(1,), (2, 3), (4,)],
        "Λ3": [(1,), (2,), (3, 4)],
        "Λ4": [(1, 2, 3), (4,)],
        "Λ5": [(1, 2), (3, 4)],
        "Λ6": [(1,), (2, 3, 4)],
        "Λ7": [(1, 2, 3, 4)],
    }
    assert n_topologies(PAPER) == 8
    for name, mask in PAPER_NAMES.items():
        assert coalitions(mask, PAPER) == expect[name]
        assert paper_name(mask, PAPER) == name
    assert links_of(0b101, PAPER) == ((1, 2), (3, 4))


def test_mask_validation():
    with pytest.raises(ValueError, match=r"expected a link bitmask in \[0, 8\)"):
        check_mask(8, PAPER)
    with pytest.raises(ValueError):
        check_mask(-1, PAPER)


def test_masks_of_decentralized_and_centralized():
    m0 = masks(0, PAPER)
    own = owners(PAPER)
    np.testing.assert_array_equal(m0["A"], own["x"][:, None] == own["x"][None, :])
    np.testing.assert_array_equal(m0["Kx"], own["u"][:, None] == own["x"][None, :])
    assert m0["P"].shape == (28, 28) and m0["W"].shape == (16, 16) and m0["Y"].shape == (4, 16)
    assert m0["L"].shape == (12, 8)
    for v in masks(7, PAPER).values():
        assert v.all()


def test_custom_graph_coalitions():
    cfg = PlatoonConfig(n_cars=5, links=[(1, 3), (2, 4), (4, 5)])
    assert coalitions(0b111, cfg) == [(1, 3), (2, 4, 5)]
    assert coalitions(0b010, cfg) == [(1,), (2, 4), (3,), (5,)]
    assert paper_name(3, cfg).startswith("mask")


def _components_bfs(n, edges):
    adj = {i: set() for i in range(n)}
    for i, j in edges:
        adj[i].add(j)
        adj[j].add(i)
    comp = [-1] * n
    for s in range(n):
        if comp[s] >= 0:
            continue
        stack = [s]
        while stack:
            v = stack.pop()
            if comp[v] >= 0:
                continue
            comp[v] = s
            stack.extend(adj[v])
    return comp


@st.composite
def graph_and_mask(draw):
    n = draw(st.integers(1, 6))
    pairs = list(itertools.combinations(range(1, n + 1), 2))
    chosen = draw(st.lists(st.sampled_from(pairs), unique=True, max_size=min(len(pairs), 7))) if pairs else []
    cfg = PlatoonConfig(n_cars=n, links=chosen)
    mask = draw(st.integers(0, n_topologies(cfg) - 1))
    return cfg, mask


@settings(max_examples=60, deadline=None)
@given(graph_and_mask())
def test_coalitions_are_connected_components(gm):
    cfg, mask = gm
    on = [(i - 1, j - 1) for i, j in links_of(mask, cfg)]
    ref = _components_bfs(cfg.n_cars, on)
    lab = coalition_labels(mask, cfg)
    for a in range(cfg.n_cars):
        for b in range(cfg.n_cars):
            assert (lab[a] == lab[b]) == (ref[a] == ref[b])
    o = owners(cfg)
    m = structure_mask(mask, cfg, o["xi"], o["xi"])
    assert np.array_equal(m, m.T)
    for r in range(len(o["xi"])):
        for c in range(len(o["xi"])):
            assert m[r, c] == (ref[o["xi"][r]] == ref[o["xi"][c]])


def test_mask_to_action_round_trips_through_both_action_formats():
    from gymnasium import spaces

    from coalenv.env import action_to_mask
    from coalenv.topology import mask_to_action

    weights = 1 << np.arange(3)
    for mask in range(8):
        bits = mask_to_action(mask, "multibinary", 3)
        assert bits.dtype == np.int8 and bits.tolist() == [mask & 1, mask >> 1 & 1, mask >> 2 & 1]
        assert action_to_mask(bits, spaces.MultiBinary(3), weights) == mask
        assert mask_to_action(mask, "discrete", 3) == mask and type(mask_to_action(mask, "discrete", 3)) is int
    masks = np.array([[0, 5], [7, 2]])
    assert mask_to_action(masks, "multibinary", 3).shape == (2, 2, 3)
    np.testing.assert_array_equal(mask_to_action(masks, "multibinary", 3) @ weights, masks)
    np.testing.assert_array_equal(mask_to_action(masks, "discrete", 3), masks)
