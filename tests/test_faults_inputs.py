"""Bad inputs get a clear error, extreme and numpy inputs a correct result.

Every bad input below is refused with the exact `CoalenvError` subclass (and
the builtin it also is) and a one-line message that names the field or the
file: configs, env options through the constructor and ``gym.make``, the
PettingZoo env's keyword arguments, reset options, actions, run configs,
hyperparameter files, sweep specs, YAML and JSON files and CLI arguments.
The positive cases check that numpy scalars and arrays give the very same
result as Python numbers and lists, and that extreme values that are valid
give finite, correct numbers.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import coalenv
from coalenv import DesignOptions, GainTable, PlatoonConfig
from coalenv.env import PlatoonEnv
from coalenv.episode import EnvOptions
from coalenv.errors import (
    ActionError,
    CoalenvError,
    ConfigError,
    ConfigTypeError,
    GainTableError,
    MissingFileError,
    NeedsResetError,
    UnknownKeyError,
    UnknownNameError,
)
from coalenv.gains import fingerprint
from coalenv.switching import SwitchingRule
from coalenv.validate import MAX_HORIZON_STEPS, load_yaml
from coalenv.vector_env import PlatoonVectorEnv

ROOT = Path(__file__).resolve().parents[1]
K = 3
BUILTIN = {
    ConfigError: ValueError,
    ConfigTypeError: TypeError,
    UnknownKeyError: TypeError,
    ActionError: ValueError,
    NeedsResetError: RuntimeError,
    UnknownNameError: KeyError,
    GainTableError: ValueError,
    MissingFileError: FileNotFoundError,
}


@dataclass
class Ctx:
    table: GainTable
    tmp: Path

    def file(self, name: str, text: str | bytes) -> Path:
        p = self.tmp / name
        p.write_bytes(text) if isinstance(text, bytes) else p.write_text(text)
        return p


@pytest.fixture
def ctx(paper_table, tmp_path) -> Ctx:
    return Ctx(paper_table, tmp_path)


def assert_refused(thunk, ctx: Ctx, cls: type, field: str) -> BaseException:
    """``thunk(ctx)`` raises exactly ``cls`` (a CoalenvError and its builtin), one line naming ``field``."""
    with pytest.raises(CoalenvError) as info:
        thunk(ctx)
    exc = info.value
    assert type(exc) is cls, f"{type(exc).__name__}: {exc}"
    assert isinstance(exc, BUILTIN[cls])
    if cls is ConfigTypeError:
        assert isinstance(exc, ValueError)  # except ValueError keeps working
    msg = str(exc)
    assert "\n" not in msg and field in msg, msg
    return exc


def case(id_: str, thunk, cls: type, field: str):
    return pytest.param(thunk, cls, field, id=id_)


def cfg(**kw):
    return lambda c: PlatoonConfig(**kw)


def env(**kw):
    return lambda c: PlatoonEnv(gain_table=c.table, **kw)


def make(**kw):
    return lambda c: gym.make("coalenv/Platoon-v0", **kw)


# ----------------------------------------------------------------------------- configs

PAPER_BLOCK = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))

CONFIG_CASES = [
    case("headway-True", cfg(headway=True), ConfigTypeError, "headway: expected a number but found True"),
    case("link_cost-True", cfg(link_cost=True), ConfigTypeError, "link_cost: expected a number but found True"),
    case("link_cost-np.True_", cfg(link_cost=np.True_), ConfigTypeError, "link_cost"),
    case("link_cost-str", cfg(link_cost="2.4"), ConfigTypeError, "link_cost"),
    case("link_cost-None", cfg(link_cost=None), ConfigTypeError, "link_cost"),
    case("link_cost-1e308", cfg(link_cost=1e308), ConfigError, "link_cost: expected a value <= 1e+12"),
    case("link_cost-huge-int", cfg(link_cost=10**400), ConfigError, "link_cost: expected a finite number"),
    case("tau-tuple-with-True", cfg(tau=(0.1, True, 0.1, 0.1)), ConfigTypeError, "tau[1]"),
    case("tau-True", cfg(tau=True), ConfigTypeError, "tau: expected a number or 4 numbers"),
    case("tau-str", cfg(tau="0.1"), ConfigTypeError, "tau"),
    case("tau-subnormal", cfg(tau=1e-310), ConfigError, "tau[0]: expected a value >= 1e-12"),
    case("tau-array-length", cfg(tau=np.full(3, 0.1)), ConfigError, "tau: expected a scalar or 4 values"),
    case("ts-1e-310", cfg(ts=1e-310), ConfigError, "ts: expected a value >= 1e-12"),
    case("ts-1e308", cfg(ts=1e308), ConfigError, "ts: expected a value <= 1e+12"),
    case("ts-minus-zero", cfg(ts=-0.0), ConfigError, "ts: expected a value > 0"),
    case("ts-nan", cfg(ts=np.float64("nan")), ConfigError, "ts: expected a finite number"),
    case("q_x-1e308", cfg(q_x=1e308), ConfigError, "q_x"),
    case("r-1e-310", cfg(r=1e-310), ConfigError, "r: expected a value >= 1e-12"),
    case("q_e-minus-zero", cfg(q_e=-0.0), ConfigError, "q_e: expected a value > 0"),
    case("headway-1e308", cfg(headway=1e308), ConfigError, "headway"),
    case("headway-negative", cfg(headway=-1e-300), ConfigError, "headway: expected a value >= 0"),
    case("n_cars-True", cfg(n_cars=True), ConfigTypeError, "n_cars: expected an integer"),
    case("n_cars-str", cfg(n_cars="4"), ConfigTypeError, "n_cars"),
    case("n_cars-half", cfg(n_cars=4.5), ConfigError, "n_cars"),
    case("n_cars-nan", cfg(n_cars=np.float64("nan")), ConfigError, "n_cars"),
    case("n_cars-1e18", cfg(n_cars=10**18), ConfigError, "n_cars: expected an integer <= 64"),
    case("n_cars-huge-int", cfg(n_cars=10**400), ConfigError, "n_cars"),
    case("n_cars-1e308-float", cfg(n_cars=1e308), ConfigError, "n_cars"),
    case("n_cars-chain-too-long", cfg(n_cars=40), ConfigError, "links: the chain of 40 cars has 39 links"),
    case("kappa-negative", cfg(kappa_steps=-1), ConfigError, "kappa_steps: expected an integer >= 0"),
    case("kappa-huge", cfg(kappa_steps=10**12), ConfigError, "kappa_steps: expected an integer <= 1000000000"),
    case("kappa-True", cfg(kappa_steps=True), ConfigTypeError, "kappa_steps"),
    case("period-huge", cfg(period_steps=10**7), ConfigError, "period_steps: expected an integer <= 1000000"),
    case("period-np-zero", cfg(period_steps=np.int64(0)), ConfigError, "period_steps: expected an integer >= 1"),
    case("links-int", cfg(links=5), ConfigTypeError, "links: expected a sequence of car pairs"),
    case("links-str", cfg(links="12"), ConfigTypeError, "links"),
    case("links-set", cfg(links={(1, 2)}), ConfigTypeError, "links"),
    case("links-dict", cfg(links={1: 2}), ConfigTypeError, "links"),
    case("links-bool-car", cfg(links=[(1, True)]), ConfigTypeError, "links[0]"),
    case("links-float-car", cfg(links=[(1, 2.5)]), ConfigError, "links[0]"),
    case("links-array-no-car", cfg(links=np.array([[1, 5]])), ConfigError, "links[0]: car 5 does not exist"),
    case("links-0d-array", cfg(links=np.array(3)), ConfigTypeError, "links"),
    case(
        "links-too-many",
        cfg(n_cars=20, links=[(i, j) for i in range(1, 8) for j in range(i + 1, 9)]),
        ConfigError,
        "links: expected at most 16 links",
    ),
    case("omega-state-bool", cfg(omega_bound_state=(1, 1, True)), ConfigTypeError, "omega_bound_state[2]"),
    case("omega-state-0d", cfg(omega_bound_state=np.array(5.0)), ConfigTypeError, "omega_bound_state"),
    case("omega-input-subnormal", cfg(omega_bound_input=1e-310), ConfigError, "omega_bound_input"),
    case(
        "p-block-bool",
        cfg(observer_p_block=((True, 0, 0), (0, 1, 0), (0, 0, 1))),
        ConfigTypeError,
        "observer_p_block[0][0]",
    ),
    case(
        "p-block-1e308",
        cfg(observer_p_block=((1e308, 0, 0), (0, 1, 0), (0, 0, 1))),
        ConfigError,
        "observer_p_block[0][0]",
    ),
    case(
        "p-block-asymmetric",
        cfg(observer_p_block=((1, 0.5, 0), (0, 1, 0), (0, 0, 1))),
        ConfigError,
        "observer_p_block: expected a finite symmetric",
    ),
    case("from_dict-links-5", lambda c: PlatoonConfig.from_dict({"links": 5}), ConfigTypeError, "links"),
    case("from_dict-list", lambda c: PlatoonConfig.from_dict([("n_cars", 4)]), ConfigTypeError, "PlatoonConfig"),
    case("from_dict-unknown", lambda c: PlatoonConfig.from_dict({"tua": 0.1}), UnknownKeyError, "tua"),
    case("design-scale-True", lambda c: DesignOptions(scale=True), ConfigTypeError, "scale"),
    case("design-processes-True", lambda c: DesignOptions(processes=True), ConfigTypeError, "processes"),
    case("design-processes-huge", lambda c: DesignOptions(processes=10**6), ConfigError, "processes"),
    case(
        "design-observer-case",
        lambda c: DesignOptions(observer="Split"),
        ConfigError,
        "observer: expected one of ('split', 'joint') but found 'Split'; did you mean 'split'?",
    ),
    case("design-analysis-None", lambda c: DesignOptions(analysis=None), ConfigError, "analysis"),
    case("design-tol-subnormal", lambda c: DesignOptions(tol=1e-310), ConfigError, "tol"),
    case("design-max_iter-zero", lambda c: DesignOptions(max_iter=0), ConfigError, "max_iter"),
    case("design-from_dict-unknown", lambda c: DesignOptions.from_dict({"scael": 1}), UnknownKeyError, "scael"),
]

# ----------------------------------------------------------------------------- env options

ENV_CASES = [
    case("horizon-True", env(horizon_s=True), ConfigTypeError, "horizon_s: expected a number but found True"),
    case("horizon-1e308", env(horizon_s=1e308), ConfigError, "horizon_s"),
    case("horizon-too-many-steps", env(horizon_s=1e11), ConfigError, "horizon_s: expected at most 1e+12 plant steps"),
    case("horizon-str", make(horizon_s="20"), ConfigTypeError, "horizon_s"),
    case("horizon-minus-zero", make(horizon_s=-0.0), ConfigError, "horizon_s: expected a finite value > 0"),
    case(
        "reward_scale-1e-310", env(reward_scale=1e-310), ConfigError, "reward_scale: expected a finite value >= 1e-12"
    ),
    case("reward_scale-zero", env(reward_scale=0.0), ConfigError, "reward_scale"),
    case("reward_scale-np.True_", env(reward_scale=np.True_), ConfigTypeError, "reward_scale"),
    case("reward_scale-inf", make(reward_scale=math.inf), ConfigError, "reward_scale"),
    case(
        "diverge_bound-1.3e154",
        env(diverge_bound=1.3e154),
        ConfigError,
        "diverge_bound: expected a finite value <= 1e+100",
    ),
    case("diverge_bound-1e308", env(diverge_bound=1e308), ConfigError, "diverge_bound"),
    case("diverge_bound-True", env(diverge_bound=True), ConfigTypeError, "diverge_bound"),
    case("diverge_penalty-1e200", env(diverge_penalty=1e200), ConfigError, "diverge_penalty"),
    case("diverge_penalty-inf", env(diverge_penalty=math.inf), ConfigError, "diverge_penalty"),
    case(
        "info_certificate-no",
        env(info_certificate="no"),
        ConfigTypeError,
        "info_certificate: expected true or false but found 'no'",
    ),
    case("info_certificate-1", env(info_certificate=1), ConfigTypeError, "info_certificate"),
    case("info_certificate-None", make(info_certificate=None), ConfigTypeError, "info_certificate"),
    case("leader-case", env(leader="Brake"), ConfigError, "leader: expected one of"),
    case("leader-None", env(leader=None), ConfigError, "leader"),
    case("action_format", make(action_format="multi"), ConfigError, "action_format"),
    case("observe-True", env(observe=True), ConfigError, "observe"),
    case("initial-0", env(initial=0), ConfigError, "initial"),
    case("integrator", env(integrator="step"), ConfigError, "integrator: expected one of ('auto', 'steps')"),
    case("worst_case", env(worst_case="boxx"), ConfigError, "worst_case"),
    case("uncertified_action", env(uncertified_action="ignore"), ConfigError, "uncertified_action"),
    case("init_scale-negative", env(init_scale=-1.0), ConfigError, "init_scale: expected a finite value >= 0"),
    case("init_scale-1e13", env(init_scale=1e13), ConfigError, "init_scale"),
    case("accel_error-True", env(accel_error=True), ConfigTypeError, "accel_error"),
    case("process_noise-nan", env(process_noise=math.nan), ConfigError, "process_noise"),
    case("measurement_noise-str", env(measurement_noise="0.1"), ConfigTypeError, "measurement_noise"),
    case("leader_amplitude-1e308", env(leader_amplitude=1e308), ConfigError, "leader_amplitude"),
    case("leader_period-1e-310", env(leader_period_s=1e-310), ConfigError, "leader_period_s"),
    case("unknown-kwarg", make(horizn_s=5.0), UnknownKeyError, "horizn_s"),
    case("options-str", env(options="abc"), ConfigTypeError, "options: expected an EnvOptions or a mapping"),
    case("options-unknown", env(options={"horizon": 5}), UnknownKeyError, "horizon"),
    case("options-bad-value", env(options={"horizon_s": True}), ConfigTypeError, "horizon_s"),
    case("config-dict", make(config={"n_cars": 3}), ConfigTypeError, "config: expected a PlatoonConfig"),
    case("gain_table-str", lambda c: PlatoonEnv(gain_table="paper.npz"), ConfigTypeError, "gain_table"),
    case("render_mode", env(render_mode="rgb"), ConfigError, "render_mode"),
    case("EnvOptions-direct", lambda c: EnvOptions(horizon_s=np.bool_(True)), ConfigTypeError, "horizon_s"),
]

# ----------------------------------------------------------------------------- reset options and actions


def reset_with(options):
    return lambda c: PlatoonEnv(gain_table=c.table).reset(seed=0, options=options)


def step_with(action, **kw):
    def run(c):
        e = PlatoonEnv(gain_table=c.table, **kw)
        e.reset(seed=0)
        e.step(action)

    return run


def dropped_table(c: Ctx) -> GainTable:
    gains = {m: g for m, g in c.table.items() if m != 3}
    return GainTable(c.table.config, c.table.options, gains, {3: "removed for the test"})


def step_dropped(c: Ctx) -> None:
    e = PlatoonEnv(gain_table=dropped_table(c))
    e.reset(seed=0)
    e.step(3)


def step_after_end(c: Ctx) -> None:
    e = PlatoonEnv(gain_table=c.table, horizon_s=1.0)
    e.reset(seed=0)
    e.step(7)
    e.step(7)


RESET_ACTION_CASES = [
    case("options-int", reset_with(5), ConfigTypeError, "reset options: expected a mapping"),
    case("state-bools", reset_with({"initial_state": [True] * 12}), ConfigTypeError, "initial_state"),
    case("state-strings", reset_with({"initial_state": ["1"] * 12}), ConfigTypeError, "initial_state"),
    case(
        "state-bool-array",
        reset_with({"initial_state": np.zeros(12, dtype=bool)}),
        ConfigTypeError,
        "initial_state: expected numbers but found bool values",
    ),
    case("state-str", reset_with({"initial_state": "0" * 12}), ConfigTypeError, "initial_state"),
    case("state-ragged", reset_with({"initial_state": [1.0, [2.0]] + [0.0] * 10}), ConfigTypeError, "initial_state"),
    case(
        "state-short",
        reset_with({"initial_state": np.zeros(11)}),
        ConfigError,
        "initial_state: expected shape (12,) but found (11,)",
    ),
    case("state-2d", reset_with({"initial_state": [[0.0] * 12]}), ConfigError, "initial_state: expected shape (12,)"),
    case(
        "state-nan",
        reset_with({"initial_state": np.full(12, np.nan)}),
        ConfigError,
        "initial_state: expected finite values",
    ),
    case("state-huge-ints", reset_with({"initial_state": [10**400] * 12}), ConfigError, "initial_state"),
    case(
        "estimate-bools",
        reset_with({"initial_state": np.zeros(12), "initial_estimate": [False] * 12}),
        ConfigTypeError,
        "initial_estimate",
    ),
    case("estimate-alone", reset_with({"initial_estimate": np.zeros(12)}), ConfigError, "'initial_state' too"),
    case("unknown-key", reset_with({"initial_stat": np.zeros(12)}), UnknownKeyError, "initial_stat"),
    case("beyond-diverge_bound", reset_with({"initial_state": np.full(12, 1e5)}), ConfigError, "exceeds diverge_bound"),
    case("reset-seed-True", lambda c: PlatoonEnv(gain_table=c.table).reset(seed=True), ConfigTypeError, "seed"),
    case(
        "reset-seed-negative",
        lambda c: PlatoonEnv(gain_table=c.table).reset(seed=-1),
        ConfigError,
        "seed: expected an integer >= 0",
    ),
    case("reset-seed-str", lambda c: PlatoonEnv(gain_table=c.table).reset(seed="3"), ConfigTypeError, "seed"),
    case("action-True", step_with(True), ActionError, "action: expected an element of Discrete(8) but found True"),
    case("action-np.True_", step_with(np.True_), ActionError, "action"),
    case("action-8", step_with(8), ActionError, "action"),
    case("action-negative", step_with(np.int64(-1)), ActionError, "action"),
    case("action-float", step_with(2.5), ActionError, "action"),
    case("action-str", step_with("7"), ActionError, "action"),
    case("action-None", step_with(None), ActionError, "action"),
    case("action-list", step_with([1, 1, 1]), ActionError, "action"),
    case("action-mb-2", step_with([1, 2, 0], action_format="multibinary"), ActionError, "MultiBinary(3)"),
    case("action-mb-str", step_with("101", action_format="multibinary"), ActionError, "action"),
    case("action-mb-short", step_with(np.ones(2), action_format="multibinary"), ActionError, "action"),
    case("action-dropped", step_dropped, ActionError, "topology 3 was dropped"),
    case("step-before-reset", lambda c: PlatoonEnv(gain_table=c.table).step(7), NeedsResetError, "reset"),
    case("step-after-end", step_after_end, NeedsResetError, "call reset() first"),
    case("table-lookup", lambda c: c.table[8], UnknownNameError, "topology 8 is not in this table"),
]

# ----------------------------------------------------------------------------- vector and PettingZoo envs


def vec(**kw):
    return lambda c: PlatoonVectorEnv(num_envs=kw.pop("num_envs", K), gain_table=c.table, **kw)


def vec_reset(**reset_kw):
    def run(c):
        PlatoonVectorEnv(num_envs=K, gain_table=c.table).reset(**reset_kw)

    return run


def vec_step(actions, reset=True):
    def run(c):
        v = PlatoonVectorEnv(num_envs=K, gain_table=c.table)
        if reset:
            v.reset(seed=0)
        v.step(actions)

    return run


def ma(**kw):
    return lambda c: coalenv.parallel_env(gain_table=c.table, **kw)


def ma_step(actions, after_end=False):
    def run(c):
        e = coalenv.parallel_env(gain_table=c.table, horizon_s=1.0)
        e.reset(seed=0)
        if after_end:
            full = {a: np.ones(2, dtype=np.int64) for a in e.possible_agents}
            e.step(full)
            e.step(full)
        e.step(actions)

    return run


ONES = {f"car_{i}": np.ones(2, dtype=np.int64) for i in range(1, 5)}

VECTOR_MA_CASES = [
    case("vec-num_envs-True", vec(num_envs=True), ConfigError, "num_envs"),
    case("vec-num_envs-zero", vec(num_envs=np.int64(0)), ConfigError, "num_envs"),
    case("vec-num_envs-str", vec(num_envs="3"), ConfigError, "num_envs"),
    case("vec-render", vec(render_mode="human"), ConfigError, "render_mode"),
    case("vec-autoreset", vec(autoreset_mode="sometimes"), ConfigError, "autoreset_mode"),
    case("vec-info_certificate", vec(info_certificate=True), ConfigError, "info_certificate"),
    case("vec-info_certificate-str", vec(info_certificate="yes"), ConfigTypeError, "info_certificate"),
    case("vec-seed-count", vec_reset(seed=[1, 2]), ConfigError, "seed: expected 3 seeds but found 2"),
    case("vec-seed-bool-entry", vec_reset(seed=[0, True, 1]), ConfigTypeError, "seed[1]"),
    case("vec-seed-True", vec_reset(seed=True), ConfigTypeError, "seed"),
    case(
        "ma-reset-seed-negative", lambda c: coalenv.parallel_env(gain_table=c.table).reset(seed=-1), ConfigError, "seed"
    ),
    case("vec-reset_mask-str", vec_reset(options={"reset_mask": ["no"] * K}), ConfigTypeError, "reset_mask"),
    case("vec-reset_mask-2", vec_reset(options={"reset_mask": [2] * K}), ConfigError, "reset_mask"),
    case(
        "vec-reset_mask-shape",
        vec_reset(options={"reset_mask": [True, False]}),
        ConfigError,
        "reset_mask: expected shape (3,)",
    ),
    case(
        "vec-state-batch",
        vec_reset(options={"initial_state": np.zeros((K - 1, 12))}),
        ConfigError,
        "initial_state: expected shape (12,) or (3, 12) but found (2, 12)",
    ),
    case("vec-state-3d", vec_reset(options={"initial_state": np.zeros((K, 12, 1))}), ConfigError, "initial_state"),
    case(
        "vec-state-bools",
        vec_reset(options={"initial_state": np.zeros((K, 12), dtype=bool)}),
        ConfigTypeError,
        "initial_state",
    ),
    case("vec-options-int", vec_reset(options=5), ConfigTypeError, "reset options"),
    case("vec-step-before-reset", vec_step(np.full(K, 7), reset=False), NeedsResetError, "before reset"),
    case("vec-action-8", vec_step(np.full(K, 8)), ActionError, "actions: expected an element of"),
    case("vec-action-bools", vec_step(np.full(K, True)), ActionError, "actions"),
    case("vec-action-count", vec_step(np.full(K + 1, 7)), ActionError, "actions"),
    case("ma-link_rule", ma(link_rule="all"), ConfigError, "link_rule: expected one of ('both', 'either')"),
    case("ma-reward", ma(reward="global"), ConfigError, "reward"),
    case("ma-render", ma(render_mode="x"), ConfigError, "render_mode"),
    case("ma-horizon-True", ma(horizon_s=True), ConfigTypeError, "horizon_s"),
    case("ma-info_certificate-yes", ma(info_certificate="yes"), ConfigTypeError, "info_certificate"),
    case("ma-unknown-kwarg", ma(rewards="team"), UnknownKeyError, "rewards"),
    case("ma-step-None", ma_step(None), ActionError, "actions: expected a dict of one action per agent"),
    case("ma-step-list", ma_step([np.ones(2)] * 4), ActionError, "actions: expected a dict"),
    case("ma-step-missing", ma_step({}), ActionError, "actions: missing an action for car_1"),
    case("ma-step-extra", ma_step({**ONES, "car_9": np.ones(2)}), ActionError, "unknown agent(s) ['car_9']"),
    case("ma-step-None-row", ma_step({**ONES, "car_1": None}), ActionError, "actions['car_1']"),
    case("ma-step-after-end", ma_step(ONES, after_end=True), NeedsResetError, "call reset() first"),
    case(
        "ma-agent",
        lambda c: coalenv.parallel_env(gain_table=c.table).observation_space("car_9"),
        UnknownNameError,
        "agent: expected one of",
    ),
    case(
        "ma-reset-options",
        lambda c: coalenv.parallel_env(gain_table=c.table).reset(options=[1]),
        ConfigTypeError,
        "reset options",
    ),
]

# ----------------------------------------------------------------------------- run configs and files


def run_cfg(data):
    from agents.common import RunConfig

    return lambda c: RunConfig.from_mapping(data)


def run_file(name, text):
    def run(c):
        from agents.common import RunConfig

        RunConfig.from_file(c.file(name, text))

    return run


def cfg_file(name, text):
    return lambda c: PlatoonConfig.from_file(c.file(name, text))


FILE_CASES = [
    case("run-platoon-5", run_cfg({"platoon": 5}), ConfigTypeError, "platoon: expected a mapping"),
    case("run-env-list", run_cfg({"env": [1]}), ConfigTypeError, "env: expected a mapping"),
    case("run-env_id-int", run_cfg({"env_id": 5}), ConfigError, "unknown env 5"),
    case("run-unknown", run_cfg({"envs": {}}), UnknownKeyError, "run config: unknown key(s) ['envs']"),
    case("run-env-unknown", run_cfg({"env": {"horizn_s": 1}}), UnknownKeyError, "horizn_s"),
    case("run-links-5", run_cfg({"platoon": {"links": 5}}), ConfigTypeError, "links: expected a sequence"),
    case("run-not-mapping", run_cfg(5), ConfigTypeError, "run config: expected a mapping"),
    case(
        "yaml-duplicate",
        cfg_file("c.yml", "link_cost: 1.0\nlink_cost: 2.0\n"),
        ConfigError,
        "c.yml: duplicate key 'link_cost' at line 2 (first at line 1)",
    ),
    case(
        "yaml-duplicate-nested",
        run_file("r.yml", "platoon:\n  n_cars: 4\n  n_cars: 3\n"),
        ConfigError,
        "duplicate key 'n_cars'",
    ),
    case(
        "yaml-duplicate-top", run_file("r.yml", "env: {}\nplatoon: {}\nenv: {}\n"), ConfigError, "duplicate key 'env'"
    ),
    case(
        "yaml-link_cost-yes",
        cfg_file("c.yml", "link_cost: yes\n"),
        ConfigTypeError,
        "link_cost: expected a number but found 'yes'",
    ),
    case("yaml-headway-on", cfg_file("c.yaml", "headway: on\n"), ConfigTypeError, "headway"),
    case(
        "yaml-link_cost-true",
        cfg_file("c.yml", "link_cost: true\n"),
        ConfigTypeError,
        "link_cost: expected a number but found True",
    ),
    case(
        "yaml-info_certificate-no",
        run_file("r.yml", "env: {info_certificate: no}\n"),
        ConfigTypeError,
        "info_certificate: expected true or false but found 'no'",
    ),
    case("yaml-inf", cfg_file("c.yml", "link_cost: .inf\n"), ConfigError, "link_cost: expected a finite number"),
    case("yaml-links-5", cfg_file("c.yml", "links: 5\n"), ConfigTypeError, "links"),
    case("yaml-list", cfg_file("c.yml", "- 1\n- 2\n"), ConfigError, "c.yml: expected a mapping"),
    case("yaml-invalid", cfg_file("c.yml", "links: [1,\n"), ConfigError, "c.yml: not valid YAML"),
    case("yaml-binary", cfg_file("c.yml", b"\xff\xfe\x00link_cost"), ConfigError, "c.yml: not a text file"),
    case("json-duplicate", cfg_file("c.json", '{"ts": 0.01, "ts": 0.02}'), ConfigError, "c.json: duplicate key 'ts'"),
    case("json-true", cfg_file("c.json", '{"link_cost": true}'), ConfigTypeError, "link_cost"),
    case("json-nan", cfg_file("c.json", '{"headway": NaN}'), ConfigError, "headway: expected a finite number"),
    case("json-invalid", cfg_file("c.json", "{"), ConfigError, "c.json: not valid JSON"),
    case("suffix", cfg_file("c.txt", "ts: 0.01\n"), ConfigError, "c.txt: expected a file ending in one of"),
    case("missing-file", lambda c: PlatoonConfig.from_file(c.tmp / "none.yml"), ConfigError, "none.yml: cannot read"),
    case("table-meta-list", lambda c: GainTable.load(c.file("t.npz", b"")), GainTableError, "t.npz"),
]


@pytest.mark.parametrize("thunk,cls,field", CONFIG_CASES + ENV_CASES + RESET_ACTION_CASES)
def test_bad_configs_options_and_actions(thunk, cls, field, ctx):
    assert_refused(thunk, ctx, cls, field)


@pytest.mark.parametrize("thunk,cls,field", VECTOR_MA_CASES + FILE_CASES)
def test_bad_vector_pettingzoo_run_configs_and_files(thunk, cls, field, ctx):
    assert_refused(thunk, ctx, cls, field)


def test_a_gain_table_whose_meta_is_not_a_mapping(ctx):
    """The meta of a table file that is a JSON list: a GainTableError naming the file, no AttributeError."""
    p = ctx.tmp / "t.npz"
    with open(p, "wb") as fh:
        np.savez(fh, meta=np.frombuffer(json.dumps([1, 2]).encode(), dtype=np.uint8))
    exc = assert_refused(lambda c: GainTable.load(p), ctx, GainTableError, str(p))
    assert "is a list" in str(exc)
    with open(p, "wb") as fh:  # topologies a list: .items() would be an AttributeError
        meta = {"format_version": 1, "config": PlatoonConfig().to_dict(), "options": DesignOptions().solver_dict()}
        np.savez(fh, meta=np.frombuffer(json.dumps({**meta, "topologies": [1]}).encode(), dtype=np.uint8))
    assert "corrupt" in str(assert_refused(lambda c: GainTable.load(p), ctx, GainTableError, str(p)))


# ----------------------------------------------------------------------------- hyperparameters and sweeps

sb3 = pytest.importorskip("stable_baselines3")


def hp_file(algo: str, body: str, env_id: str = "coalenv/Platoon-v0"):
    def run(c):
        from agents.train import load_hyperparams

        return load_hyperparams(algo, env_id, c.file("hp.yml", body))

    return run


def hp(algo: str, **kw):
    import yaml

    return hp_file(algo, yaml.safe_dump({"coalenv/Platoon-v0": kw}))


HP_CASES = [
    case(
        "n_steps-abc",
        hp_file("ppo", "coalenv/Platoon-v0: {n_steps: abc}\n"),
        ConfigTypeError,
        "hp.yml: n_steps: expected an integer >= 1 but found 'abc'",
    ),
    case("n_steps-zero", hp("ppo", n_steps=0), ConfigError, "n_steps: expected an integer >= 1"),
    case("n_steps-half", hp("a2c", n_steps=2.5), ConfigError, "n_steps"),
    case("n_steps-one-env", hp("ppo", n_steps=1, n_envs=1, batch_size=2), ConfigError, "n_steps"),
    case("batch_size-zero", hp("ppo", batch_size=0), ConfigError, "batch_size"),
    case("batch_size-one-ppo", hp("ppo", batch_size=1), ConfigError, "batch_size: expected an integer >= 2 for ppo"),
    case("batch_size-True", hp("dqn", batch_size=True), ConfigTypeError, "batch_size"),
    case(
        "policy-Cnn",
        hp("ppo", policy="CnnPolicy"),
        ConfigError,
        "policy: expected one of ['MlpPolicy'] (coalenv's observations are flat vectors) but found 'CnnPolicy'",
    ),
    case("policy-MultiInput", hp("a2c", policy="MultiInputPolicy"), ConfigError, "policy"),
    case("policy-int", hp("dqn", policy=5), ConfigError, "policy"),
    case("lr-zero", hp("ppo", learning_rate=0.0), ConfigError, "learning_rate: expected a value > 0"),
    case("lr-negative", hp("dqn", learning_rate=-1e-3), ConfigError, "learning_rate"),
    case(
        "lr-string",
        hp_file("ppo", "coalenv/Platoon-v0: {learning_rate: '3e-4'}\n"),
        ConfigTypeError,
        "learning_rate: expected a number but found '3e-4'",
    ),
    case("lr-nan", hp_file("ppo", "coalenv/Platoon-v0: {learning_rate: .nan}\n"), ConfigError, "learning_rate"),
    case("gamma-1.5", hp("ppo", gamma=1.5), ConfigError, "gamma: expected a value <= 1"),
    case("gamma-negative", hp("a2c", gamma=-0.1), ConfigError, "gamma"),
    case("gamma-yes", hp_file("dqn", "coalenv/Platoon-v0: {gamma: yes}\n"), ConfigTypeError, "gamma"),
    case("gae_lambda-2", hp("ppo", gae_lambda=2), ConfigError, "gae_lambda"),
    case("clip_range-zero", hp("ppo", clip_range=0), ConfigError, "clip_range"),
    case("ent_coef-negative", hp("a2c", ent_coef=-0.1), ConfigError, "ent_coef"),
    case("n_epochs-zero", hp("ppo", n_epochs=0), ConfigError, "n_epochs"),
    case("use_sde-true", hp("ppo", use_sde=True), ConfigError, "use_sde"),
    case(
        "normalize_advantage-no",
        hp_file("ppo", "coalenv/Platoon-v0: {normalize_advantage: no}\n"),
        ConfigTypeError,
        "normalize_advantage: expected true or false but found 'no'",
    ),
    case("n_envs-zero", hp("ppo", n_envs=0), ConfigError, "n_envs"),
    case("n_envs-huge", hp("ppo", n_envs=5000), ConfigError, "n_envs"),
    case("unknown-key", hp("ppo", foo=1), UnknownKeyError, "unknown hyperparameter(s) ['foo'] for ppo"),
    case("reserved-seed", hp("a2c", seed=1), UnknownKeyError, "'seed' is set by coalenv train itself"),
    case("dqn-key-for-ppo", hp("ppo", buffer_size=10), UnknownKeyError, "buffer_size"),
    case(
        "duplicate-key",
        hp_file("ppo", "coalenv/Platoon-v0:\n  n_steps: 64\n  n_steps: 128\n"),
        ConfigError,
        "hp.yml: duplicate key 'n_steps' at line 3",
    ),
    case("entry-not-mapping", hp_file("ppo", "coalenv/Platoon-v0: 5\n"), ConfigTypeError, "coalenv/Platoon-v0"),
    case("file-not-mapping", hp_file("ppo", "- 1\n"), ConfigError, "hp.yml: expected a mapping"),
    case("no-entry", hp_file("ppo", "coalenv/PlatoonMA-v1: {}\n"), ConfigError, "no hyperparameters for"),
    case("net_arch-zero", hp("ppo", policy_kwargs={"net_arch": [64, 0]}), ConfigError, "policy_kwargs.net_arch[1]"),
    case("net_arch-str", hp("ppo", policy_kwargs={"net_arch": "abc"}), ConfigTypeError, "net_arch"),
    case("net_arch-key", hp("ppo", policy_kwargs={"net_arch": {"p": [8]}}), UnknownKeyError, "net_arch"),
    case("policy_kwargs-5", hp("a2c", policy_kwargs=5), ConfigTypeError, "policy_kwargs"),
    case("policy_kwargs-unknown", hp("ppo", policy_kwargs={"foo": 1}), ConfigError, "foo"),
    case("buffer_class", hp("dqn", replay_buffer_class="X"), ConfigError, "replay_buffer_class"),
    case("train_freq-pair", hp("dqn", train_freq=[4, "episode"]), ConfigTypeError, "train_freq"),
    case("gradient_steps-zero", hp("dqn", gradient_steps=0), ConfigError, "gradient_steps"),
    case("exploration-2", hp("dqn", exploration_fraction=2.0), ConfigError, "exploration_fraction"),
    case("buffer_size-zero", hp("dqn", buffer_size=0), ConfigError, "buffer_size"),
    case("dqn-tau-2", hp("dqn", tau=2.0), ConfigError, "tau"),
    case("optimize_memory", hp("dqn", optimize_memory_usage=True), ConfigError, "optimize_memory_usage"),
]


def train_with(**kw):
    def run(c):
        from agents.train import train

        args = {"algo": "ppo", "env_id": None, "timesteps": 64, "seed": 0, "out": c.tmp / "run", **kw}
        train(**args, progress=False)

    return run


TRAIN_CASES = [
    case("train-timesteps-True", train_with(timesteps=True), ConfigTypeError, "timesteps"),
    case("train-timesteps-zero", train_with(timesteps=0), ConfigError, "timesteps"),
    case("train-seed-negative", train_with(seed=-1), ConfigError, "seed"),
    case("train-seed-big", train_with(seed=2**31), ConfigError, "seed: expected an integer <= 2147483647"),
    case("train-n_envs-zero", train_with(n_envs=0), ConfigError, "n_envs"),
    case("train-eval_freq-str", train_with(eval_freq="x"), ConfigTypeError, "eval_freq"),
    case("train-algo", train_with(algo="ppp"), ConfigError, "did you mean 'ppo'"),
    case("train-dqn-ma", train_with(algo="dqn", env_id="coalenv/PlatoonMA-v1"), ConfigError, "dqn"),
]


def evaluate_names(names, episodes):
    from agents.common import RunConfig
    from agents.evaluate import evaluate

    return evaluate(names, RunConfig(), episodes=episodes)


def evaluate_folder(args_yml: str, model: bytes):
    def run(c):
        folder = c.tmp / "trained"
        folder.mkdir()
        (folder / "args.yml").write_text(args_yml)
        (folder / "model.zip").write_bytes(model)
        evaluate_names([str(folder)], episodes=2)

    return run


ARGS_YML = "algo: ppo\nenv: coalenv/Platoon-v0\n"
TRAIN_CASES += [
    case("evaluate-garbage-model", evaluate_folder(ARGS_YML, b"garbage"), ConfigError, "model.zip: not a ppo model"),
    case("evaluate-args-list", evaluate_folder("- 1\n", b""), ConfigError, "args.yml: not an args.yml"),
    case("evaluate-args-algo", evaluate_folder("algo: sac\nenv: coalenv/Platoon-v0\n", b""), ConfigError, "args.yml"),
    case(
        "evaluate-no-model",
        lambda c: evaluate_names([str(c.tmp / "none.zip")], episodes=2),
        MissingFileError,
        "none.zip: no model there",
    ),
    case(
        "evaluate-episodes-True",
        lambda c: evaluate_names(["lmi"], episodes=True),
        ConfigTypeError,
        "episodes",
    ),
]


def sweep_spec(**trial):
    from agents.sweep import load_sweep

    base = {"algo": "ppo", "timesteps": 256, "hyperparams": {"ppo": {"n_steps": 64}}}
    grid = trial.pop("grid", {"seed": [0]})
    return lambda c: load_sweep({"name": "t", "trial": {**base, **trial}, "grid": grid})


def search(section):
    from agents.sweep import load_sweep

    return load_sweep({"trial": {"algo": "ppo", "timesteps": 64}, "search": section})


def sweep_file(text, name="s.yml"):
    def run(c):
        from agents.sweep import load_sweep

        load_sweep(c.file(name, text))

    return run


SWEEP_CASES = [
    case("eval_episodes-zero", sweep_spec(eval_episodes=0), ConfigError, "eval_episodes"),
    case("timesteps-True", sweep_spec(timesteps=True), ConfigTypeError, "timesteps"),
    case("seed-str", sweep_spec(seed="1", grid={"link_cost": [2.4]}), ConfigTypeError, "seed"),
    case("n_envs-huge", sweep_spec(n_envs=5000), ConfigError, "n_envs"),
    case("plots-yes", sweep_spec(plots="yes"), ConfigError, "plots"),
    case("env-info_certificate", sweep_spec(env={"info_certificate": "no"}), ConfigTypeError, "info_certificate"),
    case("platoon-link_cost-True", sweep_spec(platoon={"link_cost": True}), ConfigTypeError, "link_cost"),
    case(
        "hp-n_steps-abc",
        sweep_spec(hyperparams={"ppo": {"n_steps": "abc"}}),
        ConfigTypeError,
        "trial.hyperparams.ppo: n_steps",
    ),
    case("hp-policy-Cnn", sweep_spec(hyperparams={"ppo": {"policy": "CnnPolicy"}}), ConfigError, "policy"),
    case("hp-batch_size-zero", sweep_spec(hyperparams={"ppo": {"batch_size": 0}}), ConfigError, "batch_size"),
    case("grid-link_cost-True", sweep_spec(grid={"link_cost": [True]}), ConfigTypeError, "link_cost"),
    case("grid-horizon-1e308", sweep_spec(env={"horizon_s": 1e308}), ConfigError, "horizon_s"),
    case(
        "search-bound-1e308",
        lambda c: search({"space": {"link_cost": {"uniform": [0, 1e308]}}}),
        ConfigError,
        "link_cost",
    ),
    case(
        "search-num_samples-True",
        lambda c: search({"num_samples": True, "space": {"link_cost": {"choice": [1.0]}}}),
        ConfigTypeError,
        "num_samples",
    ),
    case(
        "file-duplicate-grid",
        sweep_file("trial: {algo: ppo, timesteps: 64}\ngrid: {seed: [0]}\ngrid: {seed: [1]}\n"),
        ConfigError,
        "s.yml: duplicate key 'grid' at line 3",
    ),
    case(
        "file-duplicate-nested",
        sweep_file("trial: {algo: ppo, timesteps: 64, timesteps: 128}\n"),
        ConfigError,
        "duplicate key 'timesteps'",
    ),
    case(
        "file-plots-yes",
        sweep_file("trial: {algo: ppo, timesteps: 64, plots: yes}\n"),
        ConfigError,
        "plots: expected true or false but found 'yes'",
    ),
    case(
        "file-json-duplicate",
        sweep_file('{"trial": {"algo": "ppo"}, "trial": {}}', "s.json"),
        ConfigError,
        "s.json: duplicate key 'trial'",
    ),
]


@pytest.mark.parametrize("thunk,cls,field", HP_CASES + TRAIN_CASES + SWEEP_CASES)
def test_bad_hyperparameters_training_arguments_and_sweep_specs(thunk, cls, field, ctx):
    assert_refused(thunk, ctx, cls, field)
    assert not (ctx.tmp / "run").exists()  # refused before anything was trained or written


# ----------------------------------------------------------------------------- CLI


CLI_CASES = [
    (["reproduce", "--horizon", "1e308"], "horizon: expected at most"),
    (["reproduce", "--horizon", "nan"], "horizon"),
    (["reproduce", "--config", "{tmp}/links.yml"], "links: expected a sequence of car pairs"),
    (["design", "--processes", "0"], "processes: expected an integer >= 1"),
    (["design", "--config", "{tmp}/dup.yml"], "duplicate key 'link_cost'"),
    (["evaluate", "--episodes", "0"], "episodes: expected an integer >= 1"),
    (["evaluate", "--episodes", "-5"], "episodes"),
    (["evaluate", "--seed", "-1", "--episodes", "2", "--policies", "lmi"], "seed"),
    (["evaluate", "--config", "{tmp}/yes.yml", "--episodes", "2"], "link_cost: expected a number but found 'yes'"),
    (["train", "--algo", "ppo", "--timesteps", "0", "--out", "{tmp}/run"], "timesteps"),
    (["train", "--algo", "ppo", "--timesteps", "10", "--seed", "-1", "--out", "{tmp}/run"], "seed"),
    (["train", "--algo", "ppo", "--timesteps", "10", "--n-envs", "0", "--out", "{tmp}/run"], "n_envs"),
    (
        ["train", "--algo", "ppo", "--timesteps", "10", "--hyperparams", "{tmp}/hp.yml", "--out", "{tmp}/run"],
        "n_steps: expected an integer >= 1 but found 'abc'",
    ),
    (["train", "--algo", "a2c", "--timesteps", "10", "--config", "{tmp}/yes.yml", "--out", "{tmp}/run"], "link_cost"),
    (["sweep", "--spec", "{tmp}/dup.yml", "--out", "{tmp}/sw"], "duplicate key 'link_cost'"),
]


def _cli_files(tmp: Path) -> None:
    (tmp / "links.yml").write_text("links: 5\n")
    (tmp / "dup.yml").write_text("link_cost: 1.0\nlink_cost: 2.0\n")
    (tmp / "yes.yml").write_text("platoon: {link_cost: yes}\n")
    (tmp / "hp.yml").write_text("coalenv/Platoon-v0: {n_steps: abc}\n")


@pytest.mark.parametrize("argv,words", CLI_CASES, ids=[" ".join(a[:3]) for a, _ in CLI_CASES])
def test_bad_cli_arguments_exit_2_with_one_line(argv, words, tmp_path, capsys):
    from agents.cli import main

    _cli_files(tmp_path)
    assert main([a.replace("{tmp}", str(tmp_path)) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"coalenv {argv[0]}: error: ") and words in err, err
    assert not (tmp_path / "run").exists() and not (tmp_path / "sw").exists()


@pytest.mark.parametrize(
    "module,argv,words",
    [
        ("agents.cli", ["evaluate", "--episodes", "0"], "episodes"),
        ("coalenv.cli", ["reproduce", "--config", "links.yml"], "links"),
    ],
)
def test_cli_subprocess_exit_2_and_one_line_of_stderr(module, argv, words, tmp_path):
    _cli_files(tmp_path)
    argv = [str(tmp_path / a) if a.endswith(".yml") else a for a in argv]
    proc = subprocess.run(
        [sys.executable, "-m", module, *argv], capture_output=True, text=True, cwd=ROOT, check=False, timeout=300
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0] and "Traceback" not in proc.stderr, proc.stderr


@pytest.mark.parametrize("exc", [ZeroDivisionError("a bug"), ValueError("a bug"), TypeError("a bug")])
def test_a_bug_in_the_cli_keeps_its_traceback(exc, monkeypatch):
    """Only CoalenvError (and OSError, a missing module) is a user error: a bare builtin is a bug."""
    import coalenv.experiment

    def broken(*a, **k):
        raise exc

    monkeypatch.setattr(coalenv.experiment, "reproduce", broken)
    with pytest.raises(type(exc), match="a bug"):
        coalenv.cli.main(["reproduce", "--horizon", "1"])


# ----------------------------------------------------------------------------- numpy inputs, extreme but valid


def test_numpy_scalars_and_arrays_give_the_same_config():
    c = PlatoonConfig(
        n_cars=np.int64(4),
        tau=np.float64(0.1),
        headway=np.float64(0.7),
        links=np.array([[1, 2], [2, 3], [3, 4]]),
        kappa_steps=np.int32(100),
        period_steps=100.0,
        omega_bound_state=np.array([10.0, 10.0, 15.0]),
        observer_p_block=np.eye(3),
    )
    assert c == PlatoonConfig.paper()
    assert fingerprint(c, DesignOptions()) == fingerprint(PlatoonConfig.paper(), DesignOptions())
    assert type(c.n_cars) is int and type(c.tau[0]) is float and type(c.links[0][0]) is int
    assert type(c.period_steps) is int and type(c.headway) is float
    c2 = PlatoonConfig(headway=-0.0)  # -0.0 is 0.0: one config, one fingerprint
    assert math.copysign(1.0, c2.headway) == 1.0
    assert fingerprint(c2, DesignOptions()) == fingerprint(PlatoonConfig(headway=0.0), DesignOptions())
    assert DesignOptions(processes=np.int64(1), scale=np.float64(1000.0)) == DesignOptions(processes=1)


def test_numpy_env_options_run_the_same_episode(paper_table):
    py = dict(horizon_s=5.0, leader="sine", process_noise=0.01, info_certificate=True, reward_scale=1000.0)
    npy = dict(
        horizon_s=np.float64(5.0),
        leader=np.str_("sine"),
        process_noise=np.float64(0.01),
        info_certificate=np.bool_(True),
        reward_scale=np.int64(1000),
    )
    assert EnvOptions(**npy) == EnvOptions(**py)
    assert type(EnvOptions(**npy).info_certificate) is bool and type(EnvOptions(**npy).horizon_s) is float
    runs = []
    for kw, x0 in ((py, np.linspace(-1, 1, 12)), (npy, list(np.linspace(-1, 1, 12)))):
        e = PlatoonEnv(gain_table=paper_table, **kw)
        obs, info = e.reset(seed=3, options={"initial_state": x0})
        out = [obs]
        for a in (7, np.int64(3), 0, 5, 7):
            obs, r, te, tr, info = e.step(a)
            out += [obs, [r], info["r"]]
        runs.append(np.concatenate(out))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_numpy_seeds_reset_like_python_ones(paper_table):
    e = PlatoonEnv(gain_table=paper_table)
    np.testing.assert_array_equal(e.reset(seed=np.int64(3))[0], e.reset(seed=3)[0])
    v = PlatoonVectorEnv(num_envs=K, gain_table=paper_table)
    np.testing.assert_array_equal(v.reset(seed=np.arange(K))[0], v.reset(seed=[0, 1, 2])[0])
    np.testing.assert_array_equal(v.reset(seed=np.int32(0))[0], v.reset(seed=0)[0])
    p = coalenv.parallel_env(gain_table=paper_table)
    a, b = p.reset(seed=np.uint8(9))[0], p.reset(seed=9)[0]
    assert all(np.array_equal(a[k], b[k]) for k in a)


def test_numpy_vector_env_sizes_and_states(paper_table):
    v = PlatoonVectorEnv(num_envs=np.int64(K), gain_table=paper_table)
    assert v.num_envs == K and type(v.num_envs) is int
    x = np.arange(12) - 6  # integers: the same states as their floats
    obs_a, _ = v.reset(seed=0, options={"initial_state": [list(x)] * K})
    obs_b, _ = v.reset(seed=0, options={"initial_state": x.astype(float)})
    obs_c, _ = v.reset(seed=0, options={"initial_state": np.tile(x, (K, 1)), "reset_mask": np.ones(K, dtype=int)})
    np.testing.assert_array_equal(obs_a, obs_b)
    np.testing.assert_array_equal(obs_a, obs_c)
    np.testing.assert_array_equal(obs_a[:, :12], np.tile(x * 0.25, (K, 1)))  # x̂ = x, scaled by 1/4


def test_yaml_reads_numbers_as_yaml_1_2(tmp_path):
    assert load_yaml("a: 1e-3\nb: 010\nc: 0x10\nd: 1_0\ne: yes\nf: true\ng: ~\nh: 2001-12-14\n", "t") == {
        "a": 0.001,
        "b": 10,
        "c": 16,
        "d": "1_0",
        "e": "yes",
        "f": True,
        "g": None,
        "h": "2001-12-14",
    }
    p = tmp_path / "c.yml"
    p.write_text("ts: 1e-2\nperiod_steps: 1e2\nkappa_steps: 1.0e2\nn_cars: 04\n")
    assert PlatoonConfig.from_file(p) == PlatoonConfig(ts=0.01, period_steps=100, kappa_steps=100, n_cars=4)


def test_one_episode_evaluations_work_and_have_no_interval(tmp_path):
    from agents.common import RunConfig
    from agents.evaluate import evaluate, markdown_table, write_outputs

    run = RunConfig.from_mapping({"env": {"horizon_s": 2.0}})
    doc = evaluate(["lmi", "centralized"], run, episodes=1, seed=np.int64(4))
    assert doc["episodes"] == 1
    for name in ("lmi", "centralized"):
        t = doc["policies"][name]["total"]
        assert t["ci95"] is None and t["mean"] == doc["policies"][name]["per_episode"][0]["total"]
    vs = doc["policies"]["centralized"]["vs_lmi"]
    d = doc["policies"]["centralized"]["per_episode"][0]["total"] - doc["policies"]["lmi"]["per_episode"][0]["total"]
    assert vs["ci95"] is None and vs["mean"] == pytest.approx(d, rel=1e-12)
    table = markdown_table(doc)
    assert f"{100 * vs['relative']:+.2f} % -" in table
    written = write_outputs(doc, tmp_path / "e.json", None)
    assert json.loads(written[0].read_text())["policies"]["lmi"]["total"]["ci95"] is None


def test_sweeps_take_numpy_values_and_one_evaluation_episode():
    from agents.sweep import load_sweep

    trial = {"algo": "ppo", "timesteps": np.int64(256), "eval_episodes": 1, "n_envs": 2.0, "plots": np.bool_(False)}
    hp = {"ppo": {"n_steps": 2.56e2, "batch_size": np.int64(64)}}
    sw = load_sweep({"trial": {**trial, "hyperparams": hp}, "grid": {"seed": np.arange(2), "link_cost": (1.0, 2.0)}})
    assert [t.seed for t in sw.trials] == [0, 0, 1, 1] and all(type(t.seed) is int for t in sw.trials)
    assert {t.eval_episodes for t in sw.trials} == {1} and type(sw.trials[0].timesteps) is int
    assert sw.trials[0].n_envs == 2 and type(sw.trials[0].n_envs) is int


def test_hyperparameters_come_back_as_python_values(tmp_path):
    from agents.train import load_hyperparams

    p = tmp_path / "hp.yml"
    p.write_text("coalenv/Platoon-v0: {n_steps: 2.56e2, learning_rate: 1e-3, policy_kwargs: {net_arch: [32.0]}}\n")
    got = load_hyperparams("ppo", "coalenv/Platoon-v0", p)
    assert got["n_steps"] == 256 and type(got["n_steps"]) is int and got["learning_rate"] == 0.001
    assert got["policy_kwargs"] == {"net_arch": [32]} and got["policy"] == "MlpPolicy"
    p.write_text("coalenv/Platoon-v0: {train_freq: 8.0, gradient_steps: -1}\n")
    got = load_hyperparams("dqn", "coalenv/Platoon-v0", p)
    assert got["train_freq"] == 8 and type(got["train_freq"]) is int and got["gradient_steps"] == -1


@pytest.mark.parametrize("method", ["box", "ellipsoid"])
def test_certificate_bounds_are_finite_and_homogeneous_up_to_the_largest_states(paper_table, method):
    """Without the link term, r_Λ is homogeneous of degree 2 in (x̂, u, √ρ): so at 1e90, finite at 1e99."""
    rule = SwitchingRule(paper_table, method)
    rng = np.random.default_rng(7)
    xh, u, rho = rng.normal(size=12), rng.normal(size=4), 2.5
    base = rule.worst_case(xh, u, rho)
    for k in (100, 200, 299):  # powers of two: every product scales exactly, so the bits do
        s = 2.0**k
        np.testing.assert_array_equal(rule.worst_case(s * xh, s * u, s * s * rho), base * s * s)
    big = rule.worst_case(1e90 * xh, 1e90 * u, 1e180 * rho)
    assert np.all(np.isfinite(big))
    np.testing.assert_allclose(big / 1e180, base, rtol=1e-12 if method == "box" else 1e-6)
    env = PlatoonEnv(gain_table=paper_table, diverge_bound=1e100, info_certificate=True, worst_case=method)
    x0 = np.full(12, 1e99 / 8)
    _, info = env.reset(options={"initial_state": x0, "initial_estimate": 0.5 * x0})
    assert np.all(np.isfinite(info["r"])) and info["r"].min() > 1e197
    obs, r, te, tr, info = env.step(7)
    assert np.all(np.isfinite(info["r"])) and np.isfinite(r) and np.all(np.isfinite(obs))


def test_extreme_valid_options_give_finite_rewards_and_observations(paper_table):
    import dataclasses

    # the smallest reward_scale: a diverging period costs exactly the penalty, scaled
    bad = {m: dataclasses.replace(g, Kx=g.Kx * 60.0) for m, g in paper_table.items()}
    table = GainTable(paper_table.config, paper_table.options, bad)
    e = PlatoonEnv(gain_table=table, reward_scale=1e-12, diverge_penalty=1e100)
    e.reset(seed=0)
    for _ in range(20):
        obs, r, te, tr, info = e.step(7)
        assert np.isfinite(r)
        if te:
            break
    assert te and r == -1e100 / 1e-12 and np.isfinite(r)
    # the longest horizon: 1e12 plant steps, and the time feature stays in its box
    e = PlatoonEnv(gain_table=paper_table, horizon_s=MAX_HORIZON_STEPS * 0.01)
    assert e.horizon_steps == MAX_HORIZON_STEPS
    obs, _ = e.reset(seed=1)
    obs, *_ = e.step(7)
    assert e.observation_space.contains(obs)
    # the smallest positive noise and the largest init box that the bound allows
    e = PlatoonEnv(gain_table=paper_table, process_noise=1e-300, init_scale=1e-300, diverge_bound=1e100)
    obs, _ = e.reset(seed=2)
    obs, r, *_ = e.step(7)
    assert np.isfinite(r) and e.observation_space.contains(obs)
