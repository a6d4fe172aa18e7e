"""`coalenv evaluate`'s hindsight rows: the exact bound, and every policy's regret against it."""

from __future__ import annotations

import pytest

from agents.common import RunConfig
from agents.evaluate import evaluate, markdown_table
from coalenv.errors import ConfigError


@pytest.fixture(scope="module")
def doc():
    return evaluate(["lmi", "random", "hindsight", "hindsight:paper", "hindsight:0.05"], RunConfig(), episodes=3)


def test_no_policy_costs_less_than_the_free_lower_bound_on_any_episode(doc):
    pol = doc["policies"]
    lower = [e["lower_bound"] for e in pol["hindsight"]["per_episode"]]
    for name, entry in pol.items():
        for e, lb in zip(entry["per_episode"], lower):
            assert e["total"] >= lb * (1 - 1e-9), name
        regret = [e["total"] - lb for e, lb in zip(entry["per_episode"], lower)]
        assert entry["regret_vs_bound"]["mean"] == pytest.approx(sum(regret) / len(regret), rel=1e-12, abs=1e-9)


def test_certified_bounds_are_ordered_by_their_room(doc):
    mean = {n: e["total"]["mean"] for n, e in doc["policies"].items()}
    # a larger budget allows more schedules (each bound's schedule is within its gap of optimal)
    tol = 0.006 * mean["lmi"]
    assert mean["hindsight"] <= mean["hindsight:0.05"] + tol
    assert mean["hindsight:0.05"] <= mean["hindsight:paper"] + tol
    assert mean["hindsight:paper"] <= mean["lmi"] + tol


def test_room_captured_is_zero_for_lmi_and_one_for_the_bound(doc):
    pol = doc["policies"]
    assert pol["lmi"]["room_captured"] == 0.0
    lmi = pol["lmi"]["total"]["mean"]
    lower = sum(e["lower_bound"] for e in pol["hindsight"]["per_episode"]) / 3
    want = (lmi - pol["hindsight"]["total"]["mean"]) / (lmi - lower)
    assert pol["hindsight"]["room_captured"] == pytest.approx(want, rel=1e-12)
    assert 0.99 <= pol["hindsight"]["room_captured"] <= 1.0 + 1e-12
    assert "room LMI → bound captured" in markdown_table(doc)


@pytest.mark.parametrize("bad", ["hindsight:abc", "hindsight:-1", "hindsight:nan"])
def test_bad_hindsight_rows_are_refused_by_name(bad):
    with pytest.raises(ConfigError, match="hindsight"):
        evaluate(["lmi", bad], RunConfig(), episodes=2)


@pytest.mark.parametrize("links", [{"link_loss": 0.2}, {"link_loss": 0.2, "link_burst": 4.0}])
def test_hindsight_rows_on_failing_links_bound_the_lmi_switcher(links):
    from coalenv.episode import EnvOptions

    doc = evaluate(["lmi", "hindsight", "hindsight:paper"], RunConfig(env=EnvOptions(**links)), episodes=3)
    pol = doc["policies"]
    rows = zip(*(pol[n]["per_episode"] for n in ("lmi", "hindsight", "hindsight:paper")))
    for lmi, free, paper in rows:
        # the LMI switcher is certified behind failing links too: no certified schedule costs less than the best
        assert free["lower_bound"] <= free["total"] <= paper["total"] * (1 + 1e-12) <= lmi["total"] * (1 + 1e-12)
        assert paper["lower_bound"] <= paper["total"]
    assert pol["hindsight"]["total"]["mean"] < pol["lmi"]["total"]["mean"]
