"""Perfect-information bounds (`coalenv.bounds`): exact against brute force, below every policy,
and the schedules really cost and certify what they say when replayed through the envs."""

import dataclasses
import itertools
import math

import gymnasium as gym
import numpy as np
import pytest

import coalenv
from coalenv import PlatoonConfig, design_gains
from coalenv.bounds import best_schedule, certificate_allows, hindsight_bound, replay_schedule
from coalenv.core import Disturbance, PlatoonCore
from coalenv.episode import (
    EnvOptions,
    certificate_bounds,
    episode_realization,
    horizon_steps_of,
    paper_initial_condition,
)
from coalenv.errors import CoalenvError, ConfigError, ConfigTypeError
from coalenv.links import certified_within
from coalenv.scenarios import get as get_scenario
from coalenv.switching import SwitchingRule

NOISY = {"leader": "random", "process_noise": 0.02, "measurement_noise": 0.01}
NOISE = {"process_noise": 0.02, "measurement_noise": 0.01}
LOSSY = {"link_loss": 0.3}
BURSTY_NOISY = {**NOISY, "link_loss": 0.3, "link_burst": 3.0}


@pytest.fixture(scope="module")
def small_tables():
    # designed without the cache (the module fixture runs outside the per-test cache folder)
    return {n: design_gains(PlatoonConfig(n_cars=n), cache=False) for n in (2, 3)}


def env_episode(table, opts, seed, actions=None, policy=None, env_id="coalenv/Platoon-v0"):
    """Run one seeded episode; return (Σ cost_total, applied topologies, infos)."""
    env = gym.make(env_id, config=table.config, gain_table=table, **opts)
    obs, info = env.reset(seed=seed)
    total, applied, infos = 0.0, [], []
    done, j = False, 0
    while not done:
        a = actions[j] if actions is not None else int(np.asarray(policy.predict(obs, deterministic=True)[0]))
        obs, _, te, tr, info = env.step(a)
        total += info["cost_total"]
        applied.append(int(info["topology"]))
        infos.append(info)
        done = te or tr
        j += 1
    return total, applied, infos


# ------------------------------------------------------------- the rule
def test_certificate_allows_is_the_budgeted_rule():
    # budget 0: the paper's rule r_new <= r_now, nothing spent
    assert certificate_allows(10.0, 10.0, 0.0, 0.0, 100.0) == (True, 0.0)
    assert certificate_allows(10.0, 9.0, 0.0, 0.0, 100.0) == (True, 0.0)
    assert certificate_allows(10.0, 10.5, 0.0, 0.0, 100.0) == (False, 0.0)
    # B r0 = 5: increases add up until they would pass 5; decreases do not refund
    assert certificate_allows(10.0, 13.0, 0.0, 0.05, 100.0) == (True, 3.0)
    assert certificate_allows(20.0, 1.0, 3.0, 0.05, 100.0) == (True, 3.0)
    assert certificate_allows(10.0, 12.0, 3.0, 0.05, 100.0) == (True, 5.0)
    assert certificate_allows(10.0, 10.5, 5.0, 0.05, 100.0) == (False, 5.0)
    assert certificate_allows(10.0, 9.0, 5.0, 0.05, 100.0) == (True, 5.0)  # spent: the strict rule
    # infinite budget: any certified topology, never a dropped one (r = inf)
    assert certificate_allows(10.0, 1e9, 0.0, math.inf, 100.0) == (True, 1e9 - 10.0)
    assert certificate_allows(10.0, math.inf, 0.0, math.inf, 100.0)[0] is False
    ok, after = certificate_allows(10.0, np.array([9.0, 11.0, 20.0]), 1.0, 0.05, 100.0)
    np.testing.assert_array_equal(ok, [True, True, False])
    np.testing.assert_array_equal(after, [1.0, 2.0, 1.0])
    with pytest.raises(ConfigError, match="budget: expected a value >= 0 but found -0.1"):
        certificate_allows(1.0, 2.0, 0.0, -0.1, 1.0)
    with pytest.raises(ConfigTypeError, match="budget: expected a number but found True"):
        certificate_allows(1.0, 2.0, 0.0, True, 1.0)
    with pytest.raises(ConfigError, match="r0: expected a finite value >= 0"):
        certificate_allows(1.0, 2.0, 0.0, 0.1, math.inf)


def test_bad_arguments_name_the_field(paper_table):
    x0, xh = paper_initial_condition()
    for cert, exc, field in (
        ("strict", ConfigError, "certificate: expected None, one of"),
        (-1.0, ConfigError, "certificate: expected a value >= 0"),
        (True, ConfigTypeError, "certificate: expected None"),
    ):
        with pytest.raises(exc, match=field):
            best_schedule(paper_table, x0, xh, 500, certificate=cert)
    with pytest.raises(ConfigError, match=r"disturbance.leader: expected finite values of shape \(500,\)"):
        best_schedule(paper_table, x0, xh, 500, Disturbance(np.zeros(400)))
    with pytest.raises(ConfigError, match=r"disturbance.process: expected finite values of shape \(500, 12\)"):
        best_schedule(paper_table, x0, xh, 450, Disturbance(np.zeros(500), np.zeros((500, 3))))
    with pytest.raises(ConfigError, match=r"x0: expected 12 finite numbers"):
        best_schedule(paper_table, x0[:5], xh, 500)
    with pytest.raises(ConfigError, match="horizon_steps: expected an integer >= 1"):
        best_schedule(paper_table, x0, xh, 0)
    with pytest.raises(ConfigError, match="rel_gap: expected a number in"):
        best_schedule(paper_table, x0, xh, 500, rel_gap=1.5)
    with pytest.raises(ConfigError, match="seed: expected an integer >= 0"):
        episode_realization(paper_table.config, {}, -1)
    assert issubclass(ConfigError, CoalenvError) and issubclass(ConfigError, ValueError)


# ------------------------------------------------------- the realization
@pytest.mark.parametrize(
    "opts,reset_options",
    [
        ({}, None),
        (NOISY, None),
        ({"leader": "sine", "process_noise": 0.01}, "given"),
        ({"initial": "paper"}, None),
        (LOSSY, None),
        (BURSTY_NOISY, "given"),
        ({"link_loss": 0.2, "link_burst": 2.0, "process_noise": 0.01}, None),
    ],
)
def test_episode_realization_is_what_the_env_draws(paper_table, opts, reset_options):
    cfg = paper_table.config
    rng = np.random.default_rng(4)
    given = None
    if reset_options:
        x0 = rng.uniform(-3, 3, 12)
        given = {"initial_state": x0, "initial_estimate": x0 + 1.0}
    actions = rng.integers(0, 8, size=20).tolist()
    env = gym.make("coalenv/Platoon-v0", **opts)
    env.reset(seed=11, options=given)
    start = env.unwrapped.state
    real = episode_realization(cfg, opts, 11, given)
    np.testing.assert_array_equal(real.x0, start["x"])
    np.testing.assert_allclose(real.xhat0, start["xhat"], rtol=0, atol=1e-15)
    assert (real.disturbance is None) == (not EnvOptions(**opts).disturbed)
    assert (real.links_up is None) == (EnvOptions(**opts).link_loss == 0)
    costs, applied, failed = [], [], 0
    for a in actions:
        *_, te, tr, info = env.step(a)
        costs.append(info["cost_total"])
        applied.append(info["topology"])
        failed += info["links_failed"] != 0
        if te or tr:
            break
    rep = replay_schedule(
        paper_table,
        real.x0,
        real.xhat0,
        actions[: len(costs)],
        real.disturbance,
        options=opts,
        links_up=real.links_up,
    )
    assert rep.total == pytest.approx(sum(costs), rel=1e-13)
    assert list(rep.topologies) == applied
    if (
        real.links_up is not None
    ):  # the env's topology is the certified one within the links the realization says are up
        within = certified_within(env.unwrapped.model.valid)
        assert applied == [int(within[a & up]) for a, up in zip(actions, real.links_up)]
        assert failed > 0
    if real.disturbance is not None:  # another seed draws another disturbance
        other = episode_realization(cfg, opts, 12, given).disturbance
        assert not np.array_equal(other.leader, real.disturbance.leader) or not np.array_equal(
            other.process, real.disturbance.process
        )


# ------------------------------------------------------------ brute force
def brute_force(table, x0, xhat0, periods, dist, budget, worst_case="auto", links_up=None):
    """Every schedule through the core (one row each); the certificate's rule restated here.

    With ``links_up`` a request applies the certified topology within its links that are up and
    pays for its own links; the certificate compares the request with the topology applied before."""
    cfg = table.config
    T = cfg.period_steps
    masks = table.masks
    scheds = np.array(list(itertools.product(masks, repeat=periods)), dtype=np.int64)
    R = len(scheds)
    core = PlatoonCore(table, R, horizon_steps=periods * T)
    core.reset(None, x0, xhat0)
    rule = SwitchingRule(table, worst_case)
    nx, nu = cfg.n_x, cfg.n_u
    total = np.zeros(R)
    feasible = np.ones(R, dtype=bool)
    spent = np.zeros(R)
    r0 = None
    for j in range(periods):
        if budget is not None:
            for i in range(R):
                r = certificate_bounds(rule, 1 << cfg.n_links, core.xhat(i), core.xi[i, nx : nx + nu], core.rho[i])
                if j == 0:
                    r0 = r[core.topology[i]]
                inc = r[scheds[i, j]] - r[core.topology[i]]
                if inc > 0:
                    if spent[i] + inc > budget * r0:
                        feasible[i] = False
                    spent[i] += inc
        d = None
        if dist is not None:
            sl = slice(j * T, (j + 1) * T)
            d = Disturbance(
                np.repeat(dist.leader[None, sl], R, axis=0),
                None if dist.process is None else np.repeat(dist.process[None, sl], R, axis=0),
                None if dist.measurement is None else np.repeat(dist.measurement[None, sl], R, axis=0),
            )
        if links_up is None:
            total += core.advance(scheds[:, j], d).total
        else:
            valid = np.zeros(1 << cfg.n_links, dtype=bool)
            valid[masks] = True
            applied = certified_within(valid)[scheds[:, j] & links_up[j]]
            total += core.advance(applied, d, charged=scheds[:, j]).total
    return scheds, total, feasible


def check_brute_force(table, o, seed, periods, certificates):
    """`hindsight_bound` of one env episode, free and under each ``(certificate, budget)``, against
    brute force over every schedule (links failing as the realization says); returns
    ``(realization, free bound, brute-force optimum, [(certified bound, certified optimum)])``."""
    real = episode_realization(table.config, o, seed)
    args = (table, real.x0, real.xhat0, periods, real.disturbance)
    scheds, total, _ = brute_force(*args, None, links_up=real.links_up)
    free = hindsight_bound(table, o, seed)
    best = total.min()
    assert free.cost == pytest.approx(best, rel=1e-10)
    assert free.lower_bound <= best <= free.cost * (1 + 1e-12)
    assert free.gap <= 2e-9 and free.exact
    # its schedule is one whose brute-force cost is the minimum
    i = int(np.flatnonzero((scheds == free.schedule).all(axis=1))[0])
    assert total[i] == pytest.approx(best, rel=1e-10)
    certified = []
    for cert, budget in certificates:
        _, _, ok = brute_force(*args, budget, links_up=real.links_up)
        b = hindsight_bound(table, o, seed, certificate=cert)
        cbest = total[ok].min()
        assert b.cost == pytest.approx(cbest, rel=1e-10), (seed, cert)
        assert b.lower_bound <= cbest * (1 + 1e-12) and b.keeps_certificate
        assert ok[int(np.flatnonzero((scheds == b.schedule).all(axis=1))[0])]
        certified.append((b, cbest))
    return real, free, best, certified


@pytest.mark.parametrize("n_cars,periods", [(2, 5), (3, 4)])
@pytest.mark.parametrize("opts", [{}, NOISY])
def test_the_bound_is_the_brute_force_optimum(small_tables, n_cars, periods, opts):
    table = small_tables[n_cars]
    cfg = table.config
    o = EnvOptions(**opts, horizon_s=periods * cfg.period_steps * cfg.ts)
    certified_differs = False
    for seed in (0, 1):
        _, _, best, certified = check_brute_force(
            table, o, seed, periods, (("paper", 0.0), (0.002, 0.002), (0.05, 0.05))
        )
        certified_differs |= any(cbest > best * (1 + 1e-6) for _, cbest in certified)
    assert certified_differs  # the certificate did bind somewhere: the comparison is not vacuous


@pytest.mark.parametrize("n_cars,periods", [(2, 5), (3, 4)])
@pytest.mark.parametrize("opts", [{"link_loss": 0.4}, {**NOISY, "link_loss": 0.4, "link_burst": 2.0}])
def test_the_bound_with_link_failures_is_the_brute_force_optimum(small_tables, n_cars, periods, opts):
    table = small_tables[n_cars]
    cfg = table.config
    o = EnvOptions(**opts, horizon_s=periods * cfg.period_steps * cfg.ts)
    every = (1 << cfg.n_links) - 1
    links_fail = failures_bind = certified_differs = requests_a_down_link = False
    for seed in (0, 1, 2):
        real, free, best, certified = check_brute_force(table, o, seed, periods, (("paper", 0.0), (0.05, 0.05)))
        assert real.links_up is not None
        # free, a request is never worth a link that is down: the schedule applies what it asks for
        assert free.topologies == free.schedule
        assert all(m & ~up == 0 for m, up in zip(free.schedule, real.links_up))
        _, reliable, _ = brute_force(table, real.x0, real.xhat0, periods, real.disturbance, None)
        failures_bind |= best > reliable.min() * (1 + 1e-9)
        certified_differs |= any(cbest > best * (1 + 1e-6) for _, cbest in certified)
        requests_a_down_link |= any(b.schedule != b.topologies for b, _ in certified)
        links_fail |= any(up != every for up in real.links_up)
    assert links_fail and failures_bind and certified_differs  # the comparisons are not vacuous
    if n_cars == 3:
        assert requests_a_down_link  # a certified request can be worth a link that is down


def test_links_all_up_give_the_reliable_bound_exactly(paper_table):
    x0, xh = paper_initial_condition()
    every = (1 << paper_table.config.n_links) - 1
    real = episode_realization(paper_table.config, NOISE, 3)
    for args in ((x0, xh, 2000, None), (real.x0, real.xhat0, 2000, real.disturbance)):
        for cert in (None, "paper"):
            a = best_schedule(paper_table, *args, certificate=cert)
            b = best_schedule(paper_table, *args, certificate=cert, links_up=[every] * 20)
            assert dataclasses.replace(a, seconds=0.0) == dataclasses.replace(b, seconds=0.0)
            assert a.topologies == a.schedule
    # and a reliable env episode has no links to draw: its realization says so
    assert real.links_up is None


def test_bad_links_up_is_refused_by_name(paper_table, small_tables):
    x0, xh = paper_initial_condition()
    for bad, exc, msg in (
        (
            [7] * 4,
            ConfigError,
            r"links_up: expected 5 link bitmasks in \[0, 7\] \(one per period\) but found shape \(4,\)",
        ),
        ([7, 7, 8, 7, 7], ConfigError, r"links_up: expected 5 link bitmasks .* but found 7\.\.8"),
        ([7, 7, -1, 7, 7], ConfigError, r"links_up: expected 5 link bitmasks .* but found -1\.\.7"),
        ([True] * 5, ConfigTypeError, r"links_up: expected 5 link bitmasks .* values of type bool"),
        ([7.0] * 5, ConfigTypeError, r"links_up: expected 5 link bitmasks .* values of type float64"),
        ("77777", ConfigTypeError, r"links_up: expected 5 link bitmasks .* or None but found str"),
        (7, ConfigTypeError, r"links_up: expected 5 link bitmasks .* or None but found int"),
    ):
        with pytest.raises(exc, match=msg):
            best_schedule(paper_table, x0, xh, 500, links_up=bad)
    with pytest.raises(ConfigError, match=r"links_up: expected 2 link bitmasks"):
        replay_schedule(paper_table, x0, xh, [7, 7], links_up=[7])
    t2 = small_tables[2]
    no_l0 = dataclasses.replace(t2, gains={m: g for m, g in t2.gains.items() if m != 0}, dropped={0: "test"})
    x2 = np.ones(6)
    with pytest.raises(
        ConfigError, match="links_up: links are down in some period but the design dropped the topology"
    ):
        best_schedule(no_l0, x2, x2, 300, links_up=[1, 0, 1])
    assert best_schedule(no_l0, x2, x2, 300, links_up=[1, 1, 1]).schedule == (1, 1, 1)  # every link up: reliable


def test_a_truncated_search_keeps_a_valid_bound(paper_table):
    x0, xh = paper_initial_condition()
    exact = best_schedule(paper_table, x0, xh, 2000)
    for kw in ({"rel_gap": 0.02}, {"max_frontier": 2, "beam_width": 0}):
        b = best_schedule(paper_table, x0, xh, 2000, **kw)
        assert b.lower_bound <= exact.cost <= b.cost
        assert b.gap == pytest.approx((b.cost - b.lower_bound) / b.cost)
    loose = best_schedule(paper_table, x0, xh, 2000, rel_gap=0.02)
    assert loose.gap <= 0.02 + 1e-9


# ------------------------------------------------------ the paper's platoon
def test_the_papers_initial_condition(paper_table):
    from coalenv.experiment import lmi_chooser, run_periods

    x0, xh = paper_initial_condition()
    lmi = run_periods(paper_table, lmi_chooser(paper_table), x0, xh, 20)
    lmi_cost = lmi["J_x"] + lmi["J_e"] + lmi["comm"]
    free = best_schedule(paper_table, x0, xh, 2000)
    assert free.schedule[:3] == (5, 1, 0) and set(free.schedule[3:]) == {0}
    assert free.cost <= 14153.2 and free.cost < 0.92 * lmi_cost  # the 14153 (rounded)
    assert free.exact and free.gap < 1e-8
    paper = best_schedule(paper_table, x0, xh, 2000, certificate="paper")
    # the best certified schedule is the LMI switcher's own
    assert paper.schedule == tuple(lmi["topologies"])
    assert paper.cost == pytest.approx(lmi_cost, rel=1e-12)
    # a budget opens room between the two
    mid = best_schedule(paper_table, x0, xh, 2000, certificate=0.02)
    assert free.cost <= mid.cost <= paper.cost and mid.cost < paper.cost - 100
    assert best_schedule(paper_table, x0, xh, 2000, certificate=math.inf).cost == pytest.approx(free.cost)


@pytest.fixture(scope="module")
def ppo_model():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO

    env = gym.make("coalenv/Platoon-v0")
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=2, seed=0, device="cpu", verbose=0)
    return model.learn(256)


@pytest.mark.parametrize("opts", [{}, NOISE])
def test_below_every_policy_on_the_same_episode(paper_table, ppo_model, opts):
    from baselines import LMISwitcher, LookaheadOracle

    lmi = LMISwitcher.from_env(gym.make("coalenv/Platoon-v0", **opts))
    oracle_env_opts = {**opts, "observe": "true"}
    oracle = LookaheadOracle.from_env(gym.make("coalenv/Platoon-v0", **oracle_env_opts))
    for seed in (3, 4):
        free = hindsight_bound(paper_table, opts, seed)
        paper = hindsight_bound(paper_table, opts, seed, certificate="paper")
        assert free.lower_bound <= free.cost <= paper.cost
        c_lmi = env_episode(paper_table, opts, seed, policy=lmi)[0]
        c_oracle = env_episode(paper_table, oracle_env_opts, seed, policy=oracle)[0]
        c_ppo = env_episode(paper_table, opts, seed, policy=ppo_model)[0]
        c_ppo_shielded = env_episode(paper_table, opts, seed, policy=ppo_model, env_id="coalenv/PlatoonShielded-v0")[0]
        for c in (c_lmi, c_oracle, c_ppo, c_ppo_shielded):
            assert free.cost <= c * (1 + 1e-12)
        # the certified bound is below every certified policy: the LMI switcher and PPO behind the shield
        assert paper.lower_bound <= paper.cost <= c_lmi * (1 + 1e-12)
        assert paper.cost <= c_ppo_shielded * (1 + 1e-12)
        assert free.cost < 0.97 * c_lmi  # the free room is real on these episodes


@pytest.mark.parametrize("opts", [{}, NOISE, {"leader": "brake"}])
def test_replayed_through_the_envs(paper_table, opts):
    for seed in (0, 5):
        free = hindsight_bound(paper_table, opts, seed)
        total, applied, _ = env_episode(paper_table, opts, seed, actions=free.schedule)
        assert applied == list(free.schedule)
        assert total == pytest.approx(free.cost, rel=1e-12)
        paper = hindsight_bound(paper_table, opts, seed, certificate="paper")
        total, applied, infos = env_episode(
            paper_table, opts, seed, actions=paper.schedule, env_id="coalenv/PlatoonShielded-v0"
        )
        assert not any(i["shielded"] for i in infos)  # the shield never replaced an action
        assert applied == list(paper.schedule)
        assert total == pytest.approx(paper.cost, rel=1e-12)


@pytest.mark.parametrize("name", ["lossy", "bursty"])
def test_lossy_bounds_replay_through_the_envs_and_stay_below_the_lmi_switcher(name):
    from baselines import LMISwitcher

    s = get_scenario(name)
    table = s.gain_table()
    noisy = {**s.env_options, **NOISE}
    requests_a_down_link = failed = False
    for opts, seed in ((dict(s.env_options), 0), (dict(s.env_options), 1), (noisy, 1)):
        free = hindsight_bound(table, opts, seed)
        total, applied, infos = env_episode(table, opts, seed, actions=free.schedule)
        assert total == pytest.approx(free.cost, rel=1e-12)
        assert applied == list(free.topologies) == list(free.schedule)
        assert free.lower_bound <= free.cost
        lmi = LMISwitcher.from_env(gym.make("coalenv/Platoon-v0", config=s.config, gain_table=table, **opts))
        c_lmi = env_episode(table, opts, seed, policy=lmi)[0]
        for cert, budget in (("paper", 0.0), (0.1, 0.1)):
            b = hindsight_bound(table, opts, seed, certificate=cert)
            total, applied, infos = env_episode(
                table, {**opts, "shield_budget": budget}, seed, actions=b.schedule, env_id="coalenv/PlatoonShielded-v0"
            )
            assert not any(i["shielded"] for i in infos)  # the shield never replaced a request
            assert [i["requested_topology"] for i in infos] == list(b.schedule)
            assert applied == list(b.topologies)
            assert total == pytest.approx(b.cost, rel=1e-12)
            assert free.lower_bound <= free.cost <= b.cost * (1 + 1e-12) <= c_lmi * (1 + 1e-12)
            assert b.lower_bound <= b.cost
            requests_a_down_link |= b.schedule != b.topologies
            failed |= any(i["links_failed"] for i in infos)
    assert failed and requests_a_down_link


def test_budgeted_schedules_keep_their_budget_in_the_envs_numbers(paper_table):
    spent_some = False
    for seed, budget in ((0, 0.02), (1, 0.05), (2, 0.01)):
        b = hindsight_bound(paper_table, {}, seed, certificate=budget)
        total, applied, infos = env_episode(paper_table, {"info_certificate": True}, seed, actions=b.schedule)
        assert total == pytest.approx(b.cost, rel=1e-12)
        # the env's own r at every decision, through the one rule
        r0 = infos[0]["r"][7]
        spent, current = 0.0, 7
        for info, mask in zip(infos, applied):
            ok, spent = certificate_allows(info["r"][current], info["r"][mask], spent, budget, r0)
            assert ok
            current = mask
        spent_some |= spent > 0
        paper = hindsight_bound(paper_table, {}, seed, certificate="paper")
        assert b.cost <= paper.cost
    assert spent_some


def test_horizon_rounds_up_to_full_periods(paper_table):
    x0, xh = paper_initial_condition()
    a = best_schedule(paper_table, x0, xh, 250)
    b = best_schedule(paper_table, x0, xh, 300)
    assert len(a.schedule) == len(b.schedule) == 3 and a.cost == b.cost
    assert horizon_steps_of(paper_table.config, EnvOptions()) == 2000
    assert coalenv.best_schedule is best_schedule


def test_import_coalenv_leaves_the_bounds_unloaded_until_asked():
    import subprocess
    import sys
    from pathlib import Path

    code = (
        "import sys, coalenv\n"
        "assert not any(m.startswith('coalenv.bounds') for m in sys.modules), 'loaded at import'\n"
        "from coalenv.bounds import best_schedule, ScheduleBound\n"
        "assert coalenv.best_schedule is best_schedule and coalenv.ScheduleBound is ScheduleBound\n"
        "print('ok')\n"
    )
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
