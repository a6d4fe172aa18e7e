"""The scenario suite: runs on named scenarios, sweep variants and the quick section, the shipped
suite spec, and a tiny suite through the real Ray engine with its table cross-checked."""

import copy
import csv
import json
import shutil
import subprocess
import sys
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
from agents.sweep.suite import FAILED, NA, NOT_RUN, combined_interval, suite_table, write_suite  # noqa: E402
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


def test_built_in_policies_run_without_the_runs_shield():
    shielded = RunConfig(SHIELDED_ID, scenario="lossy", shield_budget=0.0)
    a = evaluate(["decentralized", "random"], shielded, episodes=3)["policies"]
    b = evaluate(["decentralized", "random"], RunConfig(scenario="lossy"), episodes=3)["policies"]
    for name in ("decentralized", "random"):
        assert [e["total"] for e in a[name]["per_episode"]] == [e["total"] for e in b[name]["per_episode"]]
    # behind the shield no-links is refused at the first decision (every link is on at reset)
    env = shielded.make_env()
    env.reset(seed=0)
    assert env.step(0)[4]["shielded"]


def test_a_hindsight_schedule_is_replayed_in_the_env_and_a_bound_it_contradicts_is_refused(monkeypatch):
    import dataclasses

    import coalenv.bounds
    from agents.evaluate import make_runner

    run = RunConfig.from_mapping({"scenario": "noisy", "env": {"horizon_s": 5.0}})
    (x0, xhat0), seed = heldout_initial_states(run, 1, 0)[0], 7
    runner = make_runner("hindsight", run, 0)
    ep = runner.episode(x0, xhat0, seed)
    opts = {"initial_state": x0, "initial_estimate": xhat0}
    # the env's own episode: the noise of reset(seed) and of its steps, the schedule as actions
    env = run.make_env()
    env.reset(seed=seed, options=opts)
    charged = sum(env.step(int(a))[4]["cost_total"] for a in ep["topologies"])
    assert ep["total"] == pytest.approx(charged, rel=1e-9) and ep["lower_bound"] <= ep["total"]
    real = coalenv.bounds.hindsight_bound

    def off_by_one_percent(*a, **k):
        b = real(*a, **k)
        return dataclasses.replace(b, cost=1.01 * b.cost)

    monkeypatch.setattr(coalenv.bounds, "hindsight_bound", off_by_one_percent)
    with pytest.raises(
        ConfigError, match=r"^policies: hindsight: its schedule costs .* by the bound but .* in the env"
    ):
        runner.episode(x0, xhat0, seed)


def test_bad_scenarios_are_errors_that_name_the_field(tmp_path, capsys):
    with pytest.raises(UnknownScenarioError, match=r"^scenario: unknown name 'hetro'; valid names are \['paper'"):
        RunConfig.from_mapping({"scenario": "hetro"})
    with pytest.raises(ConfigError, match=r"unknown env 'coalenv/Platoon-Hetro-v0'.*mean 'coalenv/Platoon-Hetero"):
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
    learners = ["ppo", "dqn", "mappo", "ppo-shield-0", "ppo-shield-0.01"]
    small = [n for n in scenarios.names() if scenarios.get(n).config.n_cars == 4]
    by = {}
    for t in s.trials:
        by.setdefault((t.variant, t.scenario), []).append(t)
    # the shield's box at N = 6, the box and the bounds at N = 8, the oracle beyond N = 4: left out
    absent = {("ppo-shield-0", "chain6"), ("ppo-shield-0.01", "chain6"), ("lmi-box", "longlink8")}
    absent |= {("bounds", "longlink8")} | {("oracle", sc) for sc in scenarios.names() if sc not in small}
    assert set(by) == {(v, sc) for v in raw["grid"]["variant"] for sc in scenarios.names()} - absent
    assert len(s.trials) == (5 * 9 - 2) * 3 + 9 + (9 - 1) + len(small) + (9 - 1) == 161
    assert len({t.id for t in s.trials}) == len(s.trials)
    for (v, _), trials in by.items():
        if v in learners:
            assert sorted(t.seed for t in trials) == [0, 1, 2] and all(t.algo != "none" for t in trials)
        else:
            (t,) = trials
            assert t.algo == "none" and t.seed is None and t.timesteps is None and "seed" not in t.params
    for t in s.trials:  # every policy of a scenario on the same held-out episodes
        assert (t.eval_episodes, t.eval_seed) == (100, 0)
        assert RunConfig.from_mapping(t.run).platoon == scenarios.get(t.scenario).config
    ma = by[("mappo", "hetero")][0]
    assert (ma.algo, ma.env_id, ma.timesteps) == ("ppo", MULTI_AGENT_ID, 240000)
    for v, budget in (("ppo-shield-0", 0.0), ("ppo-shield-0.01", 0.01)):
        t = by[(v, "lossy")][0]
        assert t.env_id == SHIELDED_ID and t.run["shield_budget"] == budget and t.run["env"]["link_loss"] == 0.2
    assert by[("dqn", "paper")][0].algo == "dqn" and by[("ppo", "paper")][0].timesteps == 60000
    assert by[("bounds", "paper")][0].policies == ("hindsight", "hindsight:paper", "decentralized")
    assert by[("ppo", "chain6")][0].policies == ("decentralized",) and not by[("ppo", "chain6")][0].lmi_reference
    assert by[("reference", "longlink8")][0].policies == (
        "lmi",
        "lmi:ellipsoid",
        "centralized",
        "decentralized",
        "random",
    )
    # the quick section: one seed, short training, fewer episodes, another name and other ids
    q = sw.load_sweep(SUITE, quick=True)
    assert q.name == "suite-quick" and q.quick and "quick" not in q.spec
    assert len(q.trials) == (5 * 9 - 2) + 9 + (9 - 1) + len(small) + (9 - 1)
    assert {t.seed for t in q.trials if t.trains} == {0} and {t.eval_episodes for t in q.trials} == {10}
    assert {t.timesteps for t in q.trials if t.variant == "mappo"} == {8192}
    assert {t.timesteps for t in q.trials if t.trains and t.variant != "mappo"} == {2048}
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
            {"variants": {"ppo": {"algo": "ppo", "only": {"seed": [0, 5]}}, "ref": {"algo": "none"}}},
            ConfigError,
            r"variants\.ppo\.only\.seed: 5 is not one of grid\.seed's values \[0, 1\]",
        ),
        (
            {"variants": {"ppo": {"algo": "ppo", "only": {"scenario": ["chain7"]}}, "ref": {"algo": "none"}}},
            UnknownScenarioError,
            r"variants\.ppo\.only\.scenario: scenario: unknown name 'chain7'",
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


# ------------------------------------------------------------------ a tiny suite on the real engine


def tiny_suite_spec() -> dict:
    """The shipped suite, cut down: 2 scenarios, one seed, 256 steps, 3 held-out episodes of 5 s."""
    spec = yaml.safe_load(SUITE.read_text())
    spec.pop("quick")
    spec["name"] = "tiny-suite"
    spec["trial"].update(
        timesteps=256,
        n_envs=2,
        eval_episodes=3,
        eval_freq=10**6,
        checkpoint_freq=10**6,
        hyperparams={"ppo": {"n_steps": 64, "batch_size": 64, "n_epochs": 1}},
        env={"horizon_s": 5.0},
    )
    keep = ("ppo", "ppo-shield-0.01", "reference", "lmi-box", "bounds")
    spec["variants"] = {k: spec["variants"][k] for k in keep}
    spec["grid"] = {"scenario": ["paper", "costly"], "variant": list(keep), "seed": [0]}
    return spec


@pytest.fixture(scope="module")
def tiny_suite(tmp_path_factory):
    """The tiny suite run once on a local 2-worker Ray: (spec, sweep result, sweep folder)."""
    import os

    tmp = tmp_path_factory.mktemp("suite")
    old = os.environ.get("COALENV_CACHE_DIR")
    os.environ["COALENV_CACHE_DIR"] = str(tmp / "cache")
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        spec = tiny_suite_spec()
        res = sw.run_sweep(spec, tmp / "sw", log=lambda s: None)
    finally:
        ray.shutdown()
        if old is None:
            os.environ.pop("COALENV_CACHE_DIR")
        else:
            os.environ["COALENV_CACHE_DIR"] = old
    return spec, res, tmp / "sw"


def read_suite_csv(path: Path) -> dict[tuple[str, str], dict]:
    with open(path) as fh:
        return {(r["policy"], r["scenario"]): r for r in csv.DictReader(fh)}


def trial_of(res, variant: str, scenario: str) -> str:
    (tid,) = [
        i for i, r in res.results.items() if r["trial"]["variant"] == variant and r["params"]["scenario"] == scenario
    ]
    return tid


def test_the_tiny_suite_table_is_what_evaluate_says(tiny_suite, tmp_path):
    spec, res, out = tiny_suite
    assert not res.failed and len(res.results) == 2 * 2 + 2 * 3
    for p in ("suite.md", "suite.csv", "suite.json", "suite/paper.png", "suite/costly.png"):
        assert (out / p).stat().st_size > 0, p
    table = read_suite_csv(out / "suite.csv")
    rows = list(dict.fromkeys(k[0] for k in table))
    assert rows == ["ppo", "ppo-shield-0.01", "lmi", "lmi:ellipsoid", "centralized", "decentralized", "random"] + [
        "lmi:box",
        "hindsight",
        "hindsight:paper",
    ]
    for sc in ("paper", "costly"):
        lmi = table[("lmi", sc)]
        assert float(lmi["vs_lmi_pct"]) == 0.0 and float(lmi["vs_lmi_ci_low"]) == float(lmi["vs_lmi_ci_high"]) == 0.0
        assert table[("lmi:box", sc)]["vs_lmi_pct"] == "0.0"  # N = 4: auto is the box
        bound = table[("hindsight", sc)]
        assert abs(float(bound["regret_pct"])) < 1e-6  # the bound's own schedule: exact here
        assert float(bound["vs_lmi_pct"]) <= float(table[("hindsight:paper", sc)]["vs_lmi_pct"]) + 1e-9
        for r in table.values():
            assert r["episodes"] == "3" and r["remark"] == ""
    # an independent recomputation: `coalenv evaluate` of the trained model on the scenario
    tid = trial_of(res, "ppo", "costly")
    cfg = tmp_path / "horizon.yml"
    cfg.write_text("env: {horizon_s: 5.0}\n")
    policies = f"{out / 'trials' / tid / 'train'},lmi,hindsight"
    argv = ["evaluate", "--policies", policies, "--scenario", "costly", "--config", str(cfg), "--episodes", "3"]
    assert main([*argv, "--seed", "0", "--json", str(tmp_path / "e.json")]) == 0
    doc = json.loads((tmp_path / "e.json").read_text())
    assert doc["config"]["scenario"] == "costly" and doc["config"]["platoon"]["link_cost"] == 12.0
    model = doc["policies"]["ppo:train"]
    lmi_mean = doc["policies"]["lmi"]["total"]["mean"]
    cell = table[("ppo", "costly")]
    assert float(cell["vs_lmi_pct"]) == pytest.approx(100 * model["vs_lmi"]["relative"], rel=1e-9)
    lo, hi = model["vs_lmi"]["ci95"]
    assert float(cell["vs_lmi_ci_low"]) == pytest.approx(100 * lo / lmi_mean, rel=1e-9)
    assert float(cell["vs_lmi_ci_high"]) == pytest.approx(100 * hi / lmi_mean, rel=1e-9)
    assert float(cell["regret_pct"]) == pytest.approx(100 * model["regret_vs_bound"]["relative"], rel=1e-9)
    assert cell["n_used"] == "1" and cell["n_planned"] == "1"
    # a reference row: the decentralized policy on the paper's scenario, evaluated here
    run = RunConfig.from_mapping({"scenario": "paper", "env": {"horizon_s": 5.0}})
    ref = evaluate(["lmi", "decentralized"], run, episodes=3, seed=0)["policies"]["decentralized"]["vs_lmi"]
    assert float(table[("decentralized", "paper")]["vs_lmi_pct"]) == pytest.approx(100 * ref["relative"], rel=1e-9)
    md = (out / "suite.md").read_text()
    text = (
        f"{float(cell['vs_lmi_pct']):+.2f} [{float(cell['vs_lmi_ci_low']):+.2f}, {float(cell['vs_lmi_ci_high']):+.2f}]"
    )
    assert "| **ppo** | " in md and text in md and "## Remarks\n\nNone." in md
    # the reference trials ran once, without training: no model, one evaluate command
    ref_id = trial_of(res, "reference", "paper")
    assert not (out / "trials" / ref_id / "train").exists()
    assert (out / "trials" / ref_id / "commands.txt").read_text().count("coalenv ") == 1


def test_trials_without_a_result_or_still_retrying_are_not_shown_failed(tiny_suite, tmp_path):
    # a sweep read back while it runs: the kind of each reason comes from the trial's status
    spec, res, out = tiny_suite
    nothing = suite_table(sw.load_sweep(spec), {}, out)  # before any trial has run
    assert {c.kind for r in nothing["rows"] for c in r.cells.values()} == {NOT_RUN}
    assert nothing["rows"][0].cells["paper"].reason == "no trial of the scenario has run"
    results = copy.deepcopy(res.results)
    del results[trial_of(res, "bounds", "costly")]  # no result yet
    results[trial_of(res, "lmi-box", "costly")].update(status="retrying", metrics=None, error="worker died")
    results[trial_of(res, "ppo", "costly")].update(status="failed", metrics=None, error="boom")
    del results[trial_of(res, "ppo-shield-0.01", "costly")]
    table = suite_table(sw.load_sweep(spec), results, out)
    assert table["bound_kind"]["costly"] == NOT_RUN and table["bound_kind"]["paper"] is None
    assert table["bound_reason"]["costly"] == f"trial {trial_of(res, 'bounds', 'costly')} not run"
    rows = {r.name: r.cells for r in table["rows"]}
    assert rows["hindsight"]["costly"].kind == NOT_RUN  # the bounds trial
    assert rows["lmi:box"]["costly"].kind == NA and rows["lmi:box"]["costly"].reason == "retrying: worker died"
    assert rows["ppo"]["costly"].kind == FAILED and rows["ppo"]["costly"].reason == "seed 0 failed: boom"
    assert rows["ppo-shield-0.01"]["costly"].kind == NOT_RUN
    assert all(rows[name]["paper"].vs_lmi is not None for name in rows)
    # a finished trial whose evaluation cannot be read is a failure
    broken = tmp_path / "sw"
    shutil.copytree(out, broken)
    (broken / "trials" / trial_of(res, "ppo", "paper") / "evaluate" / "eval.json").unlink()
    cell = next(r for r in suite_table(sw.load_sweep(spec), res.results, broken)["rows"] if r.name == "ppo").cells
    assert cell["paper"].kind == FAILED
    assert cell["paper"].reason == "seed 0 finished, but its evaluate/eval.json cannot be read"


def test_the_tiny_suite_resumes_without_ray_and_is_not_overwritten(tiny_suite, tmp_path, monkeypatch):
    spec, res, out = tiny_suite
    copy_ = tmp_path / "sw"
    shutil.copytree(out, copy_)
    with pytest.raises(FileExistsError, match="continue it with --resume"):
        sw.run_sweep(spec, copy_, log=lambda s: None)

    def no_ray(*a, **k):
        raise AssertionError("Ray was started with nothing to run")

    monkeypatch.setattr(sw.engine, "ray_session", no_ray)
    again = sw.run_sweep(spec, copy_, resume=True, log=lambda s: None)
    assert again.ran == [] and (copy_ / "suite.md").read_text() == (out / "suite.md").read_text()
    # the shipped script on the same folder: nothing to run, the table copied with its command
    p = tmp_path / "tiny.yml"
    p.write_text(yaml.safe_dump(spec, sort_keys=False))
    results = tmp_path / "results" / "suite.md"
    results.parent.mkdir()
    cmd = [sys.executable, str(ROOT / "benchmarks" / "suite.py"), "--spec", str(p), "--out", str(copy_), "--resume"]
    proc = subprocess.run([*cmd, "--results", str(results)], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr
    text = results.read_text()
    assert "`python benchmarks/suite.py --spec" in text and "10 trials, 0 run by this call" in text
    body = (out / "suite.md").read_text().split("\n", 2)[2]  # past the title
    assert text.endswith(body)
    # the plots beside the copy, byte for byte
    plots = sorted(p.name for p in (copy_ / "suite").glob("*.png"))
    assert plots and sorted(p.name for p in (tmp_path / "results" / "suite").iterdir()) == plots
    for name in plots:
        assert (tmp_path / "results" / "suite" / name).read_bytes() == (copy_ / "suite" / name).read_bytes()


@pytest.mark.parametrize(
    "error",
    [
        "ConfigError: policies: hindsight: the bound does not describe this env's episodes",
        # an error whose text reads like another kind of reason is still a failure
        "RuntimeError: the disturbance seeds are not paired, not run: no policy in common",
    ],
)
def test_a_failed_reference_and_unpaired_episodes_are_shown_n_a(tiny_suite, tmp_path, error):
    spec, res, out = tiny_suite
    copy_ = tmp_path / "sw"
    shutil.copytree(out, copy_)
    results = copy.deepcopy(res.results)
    bounds = trial_of(res, "bounds", "costly")
    results[bounds].update(status="failed", metrics=None, error=error)
    # a learner trial whose witness of the pairing ran on other episodes, and one without a witness
    shielded = trial_of(res, "ppo-shield-0.01", "paper")
    p = copy_ / "trials" / shielded / "evaluate" / "eval.json"
    doc = json.loads(p.read_text())
    doc["policies"]["decentralized"]["per_episode"][0]["total"] += 1.0
    p.write_text(json.dumps(doc))
    alone = trial_of(res, "ppo", "costly")
    p = copy_ / "trials" / alone / "evaluate" / "eval.json"
    doc = json.loads(p.read_text())
    del doc["policies"]["decentralized"]
    p.write_text(json.dumps(doc))
    write_suite(sw.load_sweep(spec), results, copy_)
    table = read_suite_csv(copy_ / "suite.csv")
    for name in ("hindsight", "hindsight:paper"):
        r = table[(name, "costly")]
        assert r["vs_lmi_pct"] == "" and r["remark"] == f"failed: {error}"
        assert table[(name, "paper")]["vs_lmi_pct"] != ""
    assert (
        table[("ppo-shield-0.01", "costly")]["vs_lmi_pct"] != ""
        and table[("ppo-shield-0.01", "costly")]["regret_pct"] == ""
    )
    assert table[("ppo-shield-0.01", "paper")]["vs_lmi_pct"] == ""
    assert table[("ppo-shield-0.01", "paper")]["remark"] == (
        "seed 0: not paired: decentralized costs otherwise per episode than in the reference trial"
    )
    assert table[("ppo", "costly")]["vs_lmi_pct"] == "" and "no policy in common" in table[("ppo", "costly")]["remark"]
    assert table[("ppo", "paper")]["vs_lmi_pct"] != "" and table[("ppo", "paper")]["remark"] == ""
    md = (copy_ / "suite.md").read_text()
    # the cells name their reason, each reason is written out once below the table
    assert "| free bound `hindsight`: mean lower bound | 13" in md and " | n/a (failed, R1) |" in md
    assert f"- **R1** (the bound on costly): trial {bounds} failed: {error}" in md
    assert (
        "| **ppo** | +" in md
        and "| n/a (not paired, R2) |" in md
        and "| **ppo-shield-0.01** | n/a (not paired, R3) |" in md
    )
    assert "- **R2** (ppo on costly): seed 0: no policy in common with the scenario's reference trial" in md
    assert "| `hindsight` | -" in md and " | n/a (failed, R4) |" in md
    assert f"- **R4** (hindsight on costly, hindsight:paper on costly): failed: {error}" in md
