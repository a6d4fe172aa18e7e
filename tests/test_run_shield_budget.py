"""The shield's budget in run configs: carried to the env, kept in config.yml, refused elsewhere."""

from __future__ import annotations

import math

import pytest

from agents.common import SHIELDED_ID, RunConfig
from coalenv.errors import ConfigError
from coalenv.shield import CertificateShield


def shield_of(env) -> CertificateShield:
    while not isinstance(env, CertificateShield):
        env = env.env
    return env


@pytest.mark.parametrize("budget", [0.0, 0.05, math.inf])
def test_the_budget_reaches_the_shield_and_round_trips(budget):
    run = RunConfig.from_mapping({"env_id": SHIELDED_ID, "shield_budget": budget})
    assert shield_of(run.make_env()).budget == budget
    again = RunConfig.from_mapping(run.to_dict())
    assert again == run and again.env_kwargs()["shield_budget"] == budget


def test_the_budget_is_refused_for_an_env_without_a_shield():
    with pytest.raises(ConfigError, match="shield_budget"):
        RunConfig.from_mapping({"env_id": "coalenv/Platoon-v0", "shield_budget": 0.1})
    assert "shield_budget" not in RunConfig().to_dict()
    assert "shield_budget" not in RunConfig().env_kwargs()


@pytest.mark.parametrize("bad", [-0.1, float("nan"), True, "0.1"])
def test_bad_budgets_are_refused_by_name(bad):
    with pytest.raises(ConfigError, match="shield_budget"):
        RunConfig.from_mapping({"env_id": SHIELDED_ID, "shield_budget": bad})
