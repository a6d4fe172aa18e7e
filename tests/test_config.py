import math

import pytest

from coalenv import DesignOptions, PlatoonConfig
from coalenv.config import ConfigError, chain_links
from coalenv.gains import fingerprint


def test_paper_defaults():
    c = PlatoonConfig.paper()
    assert c.n_cars == 4 and c.tau == (0.1,) * 4 and c.headway == 0.7 and c.ts == 0.01
    assert c.links == ((1, 2), (2, 3), (3, 4))
    assert (c.q_x, c.r, c.q_e, c.link_cost) == (1.0, 0.1, 0.1, 2.4)
    assert c.kappa_steps == 100 and c.period_steps == 100
    assert (c.n_x, c.n_u, c.n_y, c.n_links) == (12, 4, 8, 3)


@pytest.mark.parametrize(
    "field,value,words",
    [
        ("n_cars", 0, "n_cars: expected an integer >= 1"),
        ("n_cars", 2.5, "n_cars"),
        ("tau", 0.0, "tau[0]: expected a value > 0"),
        ("tau", -0.1, "tau[0]"),
        ("tau", (0.1, 0.1), "tau: expected a scalar or 4 values"),
        ("ts", 0.0, "ts: expected a value > 0"),
        ("ts", math.nan, "ts: expected a finite number"),
        ("q_x", -1.0, "q_x: expected a value > 0"),
        ("r", math.inf, "r: expected a finite number"),
        ("q_e", 0.0, "q_e"),
        ("link_cost", -2.4, "link_cost: expected a value >= 0"),
        ("headway", math.nan, "headway"),
        ("period_steps", 0, "period_steps"),
        ("omega_bound_input", -1.0, "omega_bound_input"),
        ("observer_p_block", ((1, 0, 0), (0, -1, 0), (0, 0, 1)), "positive definite"),
    ],
)
def test_bad_values_name_the_field(field, value, words):
    with pytest.raises(ValueError, match=words.replace("[", r"\[").replace("]", r"\]")):
        PlatoonConfig(**{field: value})


def test_config_error_is_value_error():
    assert issubclass(ConfigError, ValueError)


@pytest.mark.parametrize(
    "links,words",
    [
        (((1, 5),), "car 5 does not exist"),
        (((0, 1),), "expected an integer >= 1"),
        (((2, 2),), "to itself"),
        (((1, 2), (2, 1)), "duplicate link"),
        (((1, 2), (1, 2)), "duplicate link"),
        (((1, 2, 3),), "expected a pair"),
    ],
)
def test_bad_links(links, words):
    with pytest.raises(ValueError, match=words):
        PlatoonConfig(links=links)


def test_custom_graph_and_isolated_cars_allowed():
    c = PlatoonConfig(n_cars=4, links=[(1, 3), (2, 4)])
    assert c.links == ((1, 3), (2, 4))
    assert chain_links(1) == ()
    assert PlatoonConfig(n_cars=1).n_links == 0


def test_from_dict_rejects_unknown_keys():
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['tua'\]; valid keys are"):
        PlatoonConfig.from_dict({"tua": 0.2})
    with pytest.raises(ValueError, match="unknown key"):
        DesignOptions.from_dict({"scael": 1.0})


def test_file_roundtrip(tmp_path):
    c = PlatoonConfig(n_cars=3, tau=(0.1, 0.2, 0.3), links=[(1, 2), (1, 3)], link_cost=1.0)
    import json

    import yaml

    (tmp_path / "c.json").write_text(json.dumps(c.to_dict()))
    (tmp_path / "c.yml").write_text(yaml.safe_dump(c.to_dict()))
    assert PlatoonConfig.from_file(tmp_path / "c.json") == c
    assert PlatoonConfig.from_file(tmp_path / "c.yml") == c


def test_fingerprint_tracks_design_fields_only():
    o = DesignOptions()
    base = fingerprint(PlatoonConfig.paper(), o)
    assert fingerprint(PlatoonConfig(link_cost=1.0), o) == base  # c does not change the gains
    assert fingerprint(PlatoonConfig(period_steps=50), o) == base
    assert fingerprint(PlatoonConfig(tau=0.2), o) != base
    assert fingerprint(PlatoonConfig.paper(), DesignOptions(scale=10.0)) != base
    assert fingerprint(PlatoonConfig.paper(), DesignOptions(processes=1)) == base


@pytest.mark.parametrize(
    "field,value,words",
    [
        ("tau", None, "tau: expected a number or 4 numbers"),
        ("tau", "fast", "tau: expected a number or 4 numbers"),
        ("links", 5, "links: expected a sequence of car pairs"),
        ("links", [5], r"links\[0\]: expected a sequence of car numbers"),
        ("omega_bound_state", 5.0, "omega_bound_state: expected a sequence"),
        ("omega_bound_state", (1, 2), "omega_bound_state: expected 3 values"),
        ("observer_p_block", ((1, 0, 0), (0, "x", 0), (0, 0, 1)), r"observer_p_block\[1\]\[1\]"),
        ("observer_p_block", ((1, 0), (0, 1)), "observer_p_block: expected 3 rows"),
    ],
)
def test_malformed_values_name_the_field(field, value, words):
    with pytest.raises(ConfigError, match=words):
        PlatoonConfig(**{field: value})


def test_reversed_link_is_the_same_link():
    assert PlatoonConfig(links=[(2, 1), (3, 2), (4, 3)]).links == PlatoonConfig.paper().links
    o = DesignOptions()
    assert fingerprint(PlatoonConfig(links=[(2, 1), (3, 2), (4, 3)]), o) == fingerprint(PlatoonConfig(), o)
    # the unused Δd, Δv bounds of V_o do not force a redesign; the acceleration bound does
    assert fingerprint(PlatoonConfig(omega_bound_state=(1, 1, 15)), o) == fingerprint(PlatoonConfig(), o)
    assert fingerprint(PlatoonConfig(omega_bound_state=(10, 10, 16)), o) != fingerprint(PlatoonConfig(), o)
