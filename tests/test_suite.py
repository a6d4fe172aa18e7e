"""The scenario suite: runs on named scenarios, sweep variants and the quick section, the shipped
suite spec, and a tiny suite through the real Ray engine with its table cross-checked."""

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import yaml

pytest.importorskip("stable_baselines3")
ray = pytest.importorskip("ray")

from agents import sweep as sw  # noqa: E402
from agents.cli import main  # noqa: E402
from agents.common import (  # noqa: E402
    MULTI_AGENT_ID,
    SHIELDED_ID,
    RunConfig,
    heldout_initial_states,
    split_env_id,
)
from agents.evaluate import evaluate, summarize  # noqa: E402
from agents.sweep.suite import combined_interval  # noqa: E402
from coalenv import scenarios  # noqa: E402
from coalenv.episode import EnvOptions  # noqa: E402
from coalenv.errors import ConfigError, UnknownScenarioError  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SUITE = ROOT / "benchmarks" / "sweeps" / "suite.yml"


# ------------------------------------------------------------------ runs on scenarios


@pytest.mark.parametrize("name", scenarios.names())
def test_a_scenario_run_config_is_the_registered_env_and_round_trips(name):
    s = scenarios.get(name)
    run = RunConfig(scenario=name)
    # the registry's env for the scenario's id has this platoon and these options
    kwargs = gym.spec(s.gym_id).kwargs
    assert kwargs["config"] == run.platoon and EnvOptions(**kwargs["options"]) == run.env
    if s.config.n_cars == 4:  # built (the model of a larger table takes seconds to build)
        env = gym.make(s.gym_id).unwrapped
        assert env.config == run.platoon and env.options == run.env
        env.close()
    assert run.to_dict()["scenario"] == name
    again = RunConfig.from_mapping(yaml.safe_load(yaml.safe_dump(run.to_dict())))
    assert again == run
    # the scenario's ids name the base env on the scenario
    assert RunConfig.from_mapping({"env_id": s.gym_id}) == run
    ma = RunConfig.from_mapping({"env_id": s.pettingzoo_id})
    assert (ma.env_id, ma.scenario, ma.multi_agent) == (MULTI_AGENT_ID, name, True)
    assert (ma.platoon, ma.env) == (run.platoon, run.env)
    assert split_env_id(s.pettingzoo_id) == (MULTI_AGENT_ID, name)


def test_explicit_keys_override_the_scenario_and_a_shielded_run_keeps_its_budget():
    chain6 = RunConfig.from_mapping({"scenario": "chain6", "platoon": {"link_cost": 3.0}})
    assert chain6.platoon == scenarios.get("chain6").config.replace(link_cost=3.0)
    six = RunConfig.from_mapping({"platoon": {"n_cars": 6}})  # over the paper's: the 6-car chain
    assert six.scenario == "paper" and six.platoon == scenarios.get("chain6").config
    bursty = RunConfig.from_mapping({"scenario": "bursty", "env": {"horizon_s": 5.0}})
    assert (bursty.env.link_loss, bursty.env.link_burst, bursty.env.horizon_s) == (0.2, 4.0, 5.0)
    shielded = RunConfig.from_mapping({"env_id": SHIELDED_ID, "scenario": "hetero", "shield_budget": 0.1})
    back = RunConfig.from_mapping(shielded.to_dict())
    assert back == shielded and back.shield_budget == 0.1 and back.platoon.tau == (0.1, 0.5, 0.1, 0.5)
    env = shielded.make_env().unwrapped
    assert env.config.tau == (0.1, 0.5, 0.1, 0.5)
    # a config file written before runs named their scenario reads as the paper's
    old = {k: v for k, v in RunConfig().to_dict().items() if k != "scenario"}
    assert RunConfig.from_mapping(old) == RunConfig()


def test_held_out_episodes_are_the_scenarios_whatever_the_env_id():
    a = heldout_initial_states(RunConfig.from_mapping({"env_id": "coalenv/Platoon-Chain6-v0"}), 4, 0)
    b = heldout_initial_states(RunConfig(MULTI_AGENT_ID, scenario="chain6"), 4, 0)
    c = heldout_initial_states(RunConfig(SHIELDED_ID, scenario="chain6", shield_budget=0.1), 4, 0)
    assert all(np.array_equal(x[0], y[0]) and np.array_equal(x[0], z[0]) for x, y, z in zip(a, b, c))
    assert a[0][0].shape == (3 * 6,)
    # every policy of one evaluation runs on those episodes and their disturbance seeds
    doc = evaluate(["lmi", "decentralized"], RunConfig(scenario="noisy", env=None), episodes=2, seed=0)
    again = evaluate(["decentralized"], RunConfig.from_mapping({"env_id": "coalenv/Platoon-Noisy-v0"}), episodes=2)
    assert [e["total"] for e in doc["policies"]["decentralized"]["per_episode"]] == [
        e["total"] for e in again["policies"]["decentralized"]["per_episode"]
    ]


def test_bad_scenarios_are_errors_that_name_the_field(tmp_path, capsys):
    with pytest.raises(UnknownScenarioError, match=r"^scenario: unknown name 'hetro'; valid names are \['paper'"):
        RunConfig.from_mapping({"scenario": "hetro"})
    with pytest.raises(
        ConfigError, match=r"unknown env 'coalenv/Platoon-Hetro-v0'.*mean 'coalenv/Platoon-Hetero"
    ):
        RunConfig.from_mapping({"env_id": "coalenv/Platoon-Hetro-v0"})
    with pytest.raises(ConfigError, match=r"scenario: coalenv/Platoon-Hetero-v0 is the scenario 'hetero'.*'paper'"):
        RunConfig.from_mapping({"env_id": "coalenv/Platoon-Hetero-v0", "scenario": "paper"})
    cfg = tmp_path / "c.yml"
    cfg.write_text("scenario: lossy\n")
    with pytest.raises(ConfigError, match=r"scenario: 'hetero' was asked for but the run config says 'lossy'"):
        RunConfig.from_file(cfg, scenario="hetero")
    argv = ["train", "--algo", "ppo", "--scenario", "hetro", "--timesteps", "8", "--out", str(tmp_path / "r")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "scenario: unknown name 'hetro'; valid names are" in err
    assert not (tmp_path / "r").exists()
    assert main(["evaluate", "--policies", "lmi", "--episodes", "1", "--scenario", "bursy"]) == 2
    assert "scenario: unknown name 'bursy'" in capsys.readouterr().err


def test_a_run_records_its_scenario_and_resume_rebuilds_it(tmp_path, capsys):
    out = tmp_path / "run"

    def argv(env, steps, *more):
        cmd = ["train", "--algo", "ppo", "--env", env, "--timesteps", str(steps), "--seed", "1", "--n-envs", "1"]
        return cmd + ["--out", str(out), "--no-progress", "--checkpoint-freq", "64", "--eval-freq", "10000", *more]

    assert main(argv("coalenv/Platoon-CostlyComm-v0", 256)) == 0
    saved = yaml.safe_load((out / "config.yml").read_text())
    assert saved["scenario"] == "costly" and saved["platoon"]["link_cost"] == 12.0
    assert yaml.safe_load((out / "args.yml").read_text())["env"] == "coalenv/Platoon-v0"
    # resume continues the run on its scenario; the paper's scenario is another run
    assert main(argv("coalenv/Platoon-v0", 512, "--scenario", "paper", "--resume")) == 2
    assert "trained with other ['config']" in capsys.readouterr().err
    assert main(argv("coalenv/Platoon-v0", 512, "--scenario", "costly", "--resume")) == 0
    assert json.loads((out / "train.json").read_text())["steps_from_checkpoint"] == 256
    # evaluate on the scenario: no warning that the platoon differs from the training one
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        doc = evaluate([str(out), "lmi"], RunConfig(scenario="costly"), episodes=2)
    assert doc["config"]["scenario"] == "costly" and len(doc["policies"]) == 2
    with pytest.warns(UserWarning, match="another platoon or env options"):
        evaluate([str(out)], RunConfig(), episodes=1)


# ------------------------------------------------------------------ variants, algo none, quick


def test_the_suite_spec_expands_every_trial_with_its_variant():
    s = sw.load_sweep(SUITE)
    raw = yaml.safe_load(SUITE.read_text())
    assert raw["grid"]["scenario"] == scenarios.names()
    learners = ["ppo", "dqn", "mappo", "ppo-shield-0", "ppo-shield-0.1"]
    small = [n for n in scenarios.names() if scenarios.get(n).config.n_cars == 4]
    assert len(s.trials) == 9 * 5 * 3 + 9 + len(small) + 9 and len({t.id for t in s.trials}) == len(s.trials)
    by = {}
    for t in s.trials:
        by.setdefault((t.variant, t.scenario), []).append(t)
    for sc in scenarios.names():
        for v in learners:
            assert sorted(t.seed for t in by[(v, sc)]) == [0, 1, 2]
        for v in ("reference", "bounds"):
            (t,) = by[(v, sc)]
            assert t.algo == "none" and t.seed is None and t.timesteps is None and "seed" not in t.params
        assert (("oracle", sc) in by) == (sc in small)
    for t in s.trials:  # every policy of a scenario on the same held-out episodes
        assert (t.eval_episodes, t.eval_seed) == (100, 0)
        assert RunConfig.from_mapping(t.run).platoon == scenarios.get(t.scenario).config
    ma = by[("mappo", "hetero")][0]
    assert (ma.algo, ma.env_id, ma.timesteps) == ("ppo", MULTI_AGENT_ID, 400000)
    for v, budget in (("ppo-shield-0", 0.0), ("ppo-shield-0.1", 0.1)):
        t = by[(v, "lossy")][0]
        assert t.env_id == SHIELDED_ID and t.run["shield_budget"] == budget and t.run["env"]["link_loss"] == 0.2
    assert by[("dqn", "paper")][0].algo == "dqn" and by[("ppo", "paper")][0].timesteps == 100000
    assert by[("bounds", "paper")][0].policies == ("lmi", "hindsight", "hindsight:paper")
    assert "oracle" not in by[("reference", "paper")][0].policies
    # the quick section: one seed, short training, fewer episodes, another name and other ids
    q = sw.load_sweep(SUITE, quick=True)
    assert q.name == "suite-quick" and q.quick and "quick" not in q.spec
    assert len(q.trials) == 9 * 5 + 9 + len(small) + 9
    assert {t.seed for t in q.trials if t.trains} == {0} and {t.eval_episodes for t in q.trials} == {10}
    assert {t.timesteps for t in q.trials if t.trains} == {4096, 16384}
    assert {t.timesteps for t in q.trials if t.variant == "mappo"} == {16384}
    assert not {t.id for t in q.trials} & {t.id for t in s.trials}


def spec_with(**changes):
    base = {
        "name": "v",
        "trial": {"timesteps": 64, "eval_episodes": 2, "plots": False},
        "variants": {"ppo": {"algo": "ppo"}, "ref": {"algo": "none", "policies": ["decentralized"]}},
        "grid": {"scenario": ["paper", "costly"], "variant": ["ppo", "ref"], "seed": [0, 1]},
    }
    for k, v in changes.items():
        base[k] = v
    return base


@pytest.mark.parametrize(
    "change,cls,match",
    [
        (
            {"grid": {"scenario": ["paper", "hetro"], "variant": ["ppo"]}},
            UnknownScenarioError,
            r"grid trial \(scenario='hetro', variant='ppo'\): scenario: unknown name 'hetro'; valid names are",
        ),
        (
            {"grid": {"variant": ["ppo", "reff"]}},
            ConfigError,
            r"grid\.variant: unknown variant 'reff'; valid names are \['ppo', 'ref'\]; did you mean 'ref'\?",
        ),
        ({"variants": {"ppo": {"algoo": "ppo"}}}, ConfigError, r"unknown variants\.ppo key 'algoo'; did you mean"),
        (
            {"variants": {"ppo": {"algo": "ppo", "scenario": "noisy"}}},
            ConfigError,
            r"variants\.ppo\.scenario: grid\.scenario sweeps it too",
        ),
        (
            {"variants": {"ppo": {"algo": "ppo", "only": {"scenario": ["chain6"]}}}},
            ConfigError,
            r"variants\.ppo\.only\.scenario: 'chain6' is not one of grid\.scenario's values",
        ),
        (
            {"variants": {"ppo": {"algo": "ppo"}, "ref": {"algo": "none", "policies": ["hindsight:-1"]}}},
            ConfigError,
            r"grid trial \(scenario='paper', variant='ref', seed=0\): policies: hindsight:-1: the budget",
        ),
        (
            {"variants": {"ppo": {"algo": "ppo"}, "ref": {"algo": "nne"}}},
            ConfigError,
            r"variant='ref'.*algo: expected one of \[.*'none'\] but found 'nne'; did you mean 'none'",
        ),
        (
            {"variants": {"sh": {"algo": "ppo", "shield_budget": 0.1}}, "grid": {"variant": ["sh"]}},
            ConfigError,
            r"variant='sh'\): shield_budget: only coalenv/PlatoonShielded-v0 has a shield",
        ),
        ({"grid": {"seed": [0]}}, ConfigError, r"variants: defined but never used; sweep them with grid\.variant"),
        ({"variants": None}, ConfigError, r"grid\.variant: the spec has no variants section"),
        ({"quick": {"trail": {}}}, ConfigError, r"unknown quick key 'trail'; did you mean 'trial'\?"),
    ],
)
def test_bad_variants_and_scenarios_are_errors_before_ray(tmp_path, monkeypatch, change, cls, match):
    def no_ray(*a, **k):
        raise AssertionError("Ray was started for an invalid spec")

    monkeypatch.setattr(sw.engine, "ray_session", no_ray)
    s = spec_with(**change)
    if s.get("variants") is None:
        s.pop("variants")
    with pytest.raises(cls, match=match):
        sw.run_sweep(s, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_a_reference_variant_runs_once_and_quick_needs_its_section(tmp_path, capsys):
    s = sw.load_sweep(spec_with())
    assert [(t.variant, t.scenario, t.seed) for t in s.trials] == [
        ("ppo", "paper", 0),
        ("ppo", "paper", 1),
        ("ref", "paper", None),
        ("ppo", "costly", 0),
        ("ppo", "costly", 1),
        ("ref", "costly", None),
    ]
    assert s.notes == ["ref: train nothing (algo none), so each runs once per setting, not once per seed"]
    # a change of training settings is not a new reference trial (resume keeps it)
    other = sw.load_sweep(spec_with(trial={"timesteps": 128, "eval_episodes": 2, "plots": False}))
    assert {t.id for t in other.trials if not t.trains} == {t.id for t in s.trials if not t.trains}
    assert not {t.id for t in other.trials if t.trains} & {t.id for t in s.trials if t.trains}
    cmds = sw.trial_commands(s.trials[2])
    assert cmds[0] is None and cmds[1][:4] == ["coalenv", "evaluate", "--policies", "lmi,decentralized"]
    with pytest.raises(ConfigError, match=r"--quick: the spec has no quick section"):
        sw.load_sweep(spec_with(), quick=True)
    p = tmp_path / "v.yml"
    p.write_text(yaml.safe_dump(spec_with()))
    assert main(["sweep", str(p), "--quick", "--out", str(tmp_path / "o")]) == 2
    assert "--quick: the spec has no quick section" in capsys.readouterr().err
    assert main(["sweep", str(p), "--spec", str(p), "--out", str(tmp_path / "o")]) == 2
    assert "give the spec once" in capsys.readouterr().err


# ------------------------------------------------------------------ the seeds-and-episodes interval


def test_the_combined_interval_is_the_paired_t_interval_for_one_seed_and_covers_both_sources():
    rng = np.random.default_rng(3)
    d = rng.normal(5.0, 2.0, size=(1, 30))
    mean, ci = combined_interval(d)
    ref = summarize(list(d[0]))
    assert mean == pytest.approx(ref["mean"], rel=1e-12) and ci == pytest.approx(tuple(ref["ci95"]), rel=1e-12)
    seeds = rng.normal(0.0, 1.0, size=(4, 1))  # one episode: the t-interval over the seeds
    assert combined_interval(seeds)[1] == pytest.approx(tuple(summarize(list(seeds[:, 0]))["ci95"]), rel=1e-12)
    assert combined_interval(np.ones((1, 1))) == (1.0, None)
    # crossed seeds x episodes with both effects: the interval covers the true mean at >= 95 %
    # (an interval of the episodes alone would not: the seed effect is shared by every episode)
    hits = narrow = 0
    for _ in range(1500):
        x = rng.normal(0, 1.0, (3, 1)) + rng.normal(0, 2.0, (1, 40)) + rng.normal(0, 0.5, (3, 40))
        lo, hi = combined_interval(x)[1]
        hits += lo <= 0.0 <= hi
        e_lo, e_hi = combined_interval(x.mean(axis=0, keepdims=True))[1]
        narrow += e_lo <= 0.0 <= e_hi
    assert hits / 1500 >= 0.95 and narrow / 1500 < 0.9
