"""The budgeted certificate shield and what it guarantees (docs/certificate_budget.md).

Every property is checked on the real trajectory with the true state (``env.state``),
recomputed here from the gain table: the per-period decrease of ``V_Λ = ξᵀP_Λξ``, the
soundness of ``r`` (``V_Λ ≤ r_Λ - κc|Λ|``), the budget's accounting, the cost bound of
the theorem with the exact infinite-horizon tail, the boundedness recursion, and the
decay of the state.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

import coalenv  # noqa: F401  (registers the envs)
from coalenv.closedloop import period_jumps
from coalenv.episode import paper_initial_condition
from coalenv.errors import ConfigError
from coalenv.model import observer_matrix
from coalenv.shield import SHIELD_INFO_KEYS, CertificateShield
from coalenv.switching import SwitchingRule, budget_allows, check_budget
from coalenv.topology import n_links_on

INF = math.inf
BUDGETS = (0.0, 1e-4, 1e-3, 0.01, 0.1, 1.0, INF)
#: Relative round-off allowed on inequalities between quantities of the size of r(0).
TOL = 1e-9


class Constants:
    """What the checks need per topology, computed once from the shipped table."""

    def __init__(self, table) -> None:
        cfg = table.config
        self.masks = list(table.masks)
        self.P = {m: table[m].P for m in self.masks}
        self.comm = {m: cfg.kappa_steps * cfg.link_cost * n_links_on(m) for m in self.masks}
        jumps = period_jumps(table)
        # exact infinite-horizon J_x + J_e from a decision if the topology is kept: X = ΦᵀXΦ + G
        self.tail = {
            m: scipy.linalg.solve_discrete_lyapunov(jumps[m].Phi.T, jumps[m].Gx + jumps[m].Ge) for m in self.masks
        }
        # one period's contraction of V_Λ: λ_max(L⁻¹ΦᵀPΦL⁻ᵀ), P = LLᵀ
        self.lam = {}
        for m in self.masks:
            li = np.linalg.inv(np.linalg.cholesky(self.P[m]))
            phi = jumps[m].Phi
            self.lam[m] = float(np.linalg.eigvalsh(li @ phi.T @ self.P[m] @ phi @ li.T)[-1])
        rule = SwitchingRule(table)
        h = rule.worst_case(np.zeros(cfg.n_x), np.zeros(cfg.n_u), 1.0)  # max of δᵀMᵀPMδ over the unit box
        self.h = dict(zip(rule.masks.tolist(), h.tolist()))
        self.pbold = observer_matrix(cfg)


@pytest.fixture(scope="module")
def const(paper_table) -> Constants:
    return Constants(paper_table)


def shield_of(env: gym.Env) -> CertificateShield:
    """The `CertificateShield` inside the wrappers that ``gym.make`` adds."""
    while not isinstance(env, CertificateShield):
        env = env.env
    return env


def xi_of(state: dict) -> np.ndarray:
    return np.concatenate([state["x"], state["u"], state["xhat"] - state["x"]])


def run_ledger(env: gym.Env, const: Constants, seed: int, actions, budget: float) -> dict:
    """Run one episode and check, step by step, every link of the derivation; return the totals."""
    base = env.unwrapped
    _, info = env.reset(seed=seed)
    r0 = info["shield_r0"]
    assert info["shield_budget_spent"] == 0.0 and info["shielded"] is False
    assert info["shield_budget_left"] == (INF if budget == INF else budget * r0)
    scale = TOL * r0
    spent = 0.0
    gamma = 0.0  # Σ over switches of the certificate's slack W_t(Λ_{t-1}) - V_{Λ_{t-1}}(ξ_t)
    j_ep = 0.0
    r = base.certificate_bounds()
    assert r0 == r[base.state["topology"]]
    for n, a in enumerate(actions):
        state = base.state
        cur = state["topology"]
        xi = xi_of(state)
        e = state["xhat"] - state["x"]
        assert e @ const.pbold @ e <= state["rho"] * (1 + TOL) + 1e-12  # the truth is in E(𝐏, x̂, ρ)
        for m in const.masks:  # soundness of r: V_Λ(ξ) <= r_Λ - κc|Λ|
            assert xi @ const.P[m] @ xi <= r[m] - const.comm[m] + scale
        safe = set(shield_of(env).safe_topologies().tolist())
        left_before = info["shield_budget_left"]
        _, _, te, tr, info = env.step(a)
        lam = info["topology"]
        assert info["shielded"] == (a not in safe) and info["requested_topology"] == a
        assert lam == (cur if info["shielded"] else a)
        allowed, _ = budget_allows(r[cur], r[a], spent, budget, r0)
        assert allowed == (not info["shielded"])
        inc = r[lam] - r[cur]
        if inc > 0:
            assert budget == INF or spent + inc <= budget * r0  # an increase fits in what was left
            assert inc <= left_before + scale
            spent = spent + inc
        assert info["shield_budget_spent"] == spent  # the same sum, in the same order
        if lam != cur and n > 0:
            gamma += (r[cur] - const.comm[cur]) - xi @ const.P[cur] @ xi
        period = info["cost_J_x"] + info["cost_J_e"]
        j_ep += period
        nxt = base.state
        xi2 = xi_of(nxt)
        v_now, v_next = xi @ const.P[lam] @ xi, xi2 @ const.P[lam] @ xi2
        assert period + v_next <= v_now * (1 + TOL)  # the analysis LMI over one period
        r2 = base.certificate_bounds()
        # boundedness lemma: W_{n+1}(Λ) <= (sqrt(λ_Λ W_n(Λ)) + 2 sqrt(ρ_{n+1} h_Λ))²
        w_now, w_next = r[lam] - const.comm[lam], r2[lam] - const.comm[lam]
        grow = (math.sqrt(const.lam[lam] * w_now) + 2.0 * math.sqrt(nxt["rho"] * const.h[lam])) ** 2
        assert w_next <= grow * (1 + TOL) + scale
        r = r2
        if te or tr:
            break
    assert spent <= (INF if budget == INF else budget * r0)
    last = base.state["topology"]
    xi = xi_of(base.state)
    return {
        "r0": r0,
        "spent": spent,
        "gamma": gamma,
        "J": j_ep,
        "tail": xi @ const.tail[last] @ xi,
        "V_end": xi @ const.P[last] @ xi,
        "comm_end": const.comm[last],
    }


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 100_000),
    budget=st.sampled_from(BUDGETS),
    actions=st.lists(st.integers(0, 7), min_size=20, max_size=20),
)
def test_cost_bound_and_accounting_hold_on_random_episodes(paper_table, const, seed, budget, actions):
    env = gym.make("coalenv/PlatoonShielded-v0", shield_budget=budget, gain_table=paper_table)
    out = run_ledger(env, const, seed, actions, budget)
    r0 = out["r0"]
    # the theorem: J_x + J_e over [0, ∞) (episode, then the last topology kept) + κc|Λ_last|
    #   <= J_ep + V_end + κc|Λ_last| <= r(0) + spent + Γ <= (1 + B) r(0) + Γ
    lhs_exact = out["J"] + out["tail"] + out["comm_end"]
    lhs = out["J"] + out["V_end"] + out["comm_end"]
    assert lhs_exact <= lhs * (1 + TOL)
    assert lhs <= r0 + out["spent"] + out["gamma"] + TOL * r0
    if budget < INF:
        assert out["spent"] <= budget * r0


def test_bound_is_tight_with_a_known_state(paper_table, const):
    """x̂(0) = x(0) (ρ = 0) and the centralized topology kept: Γ = 0 and the bound is within 0.2 %."""
    env = gym.make("coalenv/PlatoonShielded-v0", gain_table=paper_table)
    x0, _ = paper_initial_condition()
    _, info = env.reset(options={"initial_state": x0, "initial_estimate": x0})
    r0 = info["shield_r0"]
    j = 0.0
    done = False
    while not done:
        _, _, te, tr, info = env.step(7)
        assert not info["shielded"]
        j += info["cost_J_x"] + info["cost_J_e"]
        done = te or tr
    xi = xi_of(env.unwrapped.state)
    lhs = j + xi @ const.tail[7] @ xi + const.comm[7]
    assert lhs <= r0
    assert lhs >= 0.998 * r0


def test_budget_zero_is_the_papers_shield_bit_for_bit(paper_table):
    """B = 0 against the paper's rule written out: same actions, observations, rewards and infos."""
    rng = np.random.default_rng(7)
    for seed in range(4):
        shielded = gym.make("coalenv/PlatoonShielded-v0", shield_budget=0.0, gain_table=paper_table)
        plain = gym.make("coalenv/Platoon-v0", gain_table=paper_table)
        base = plain.unwrapped
        obs_a, info_a = shielded.reset(seed=seed)
        obs_b, info_b = plain.reset(seed=seed)
        assert np.array_equal(obs_a, obs_b)
        done = False
        n_shielded = 0
        while not done:
            a = int(rng.integers(0, 8))
            r = base.certificate_bounds()
            cur = base.state["topology"]
            applied = a if r[a] <= r[cur] else cur  # the paper's switching condition
            obs_a, rew_a, te_a, tr_a, info_a = shielded.step(a)
            obs_b, rew_b, te_b, tr_b, info_b = plain.step(applied)
            assert np.array_equal(obs_a, obs_b) and rew_a == rew_b and (te_a, tr_a) == (te_b, tr_b)
            assert info_a["shielded"] == (applied != a) and info_a["shield_budget_spent"] == 0.0
            assert info_a["shield_budget_left"] == 0.0
            for key, value in info_b.items():
                if key != "requested_topology":
                    assert np.array_equal(info_a[key], value), key
            assert info_a["requested_topology"] == a
            n_shielded += info_a["shielded"]
            done = te_a or tr_a
        assert n_shielded > 0  # the rule was exercised


def test_once_the_budget_is_spent_r_never_increases(paper_table):
    """Budget set to exactly the first increase a free episode makes: afterwards, only the paper's rule."""
    actions = np.random.default_rng(3).integers(0, 8, size=20).tolist()
    free = gym.make("coalenv/PlatoonShielded-v0", shield_budget=INF, gain_table=paper_table)
    _, info = free.reset(seed=11)
    r0 = info["shield_r0"]
    first = None
    for a in actions:
        _, _, _, _, info = free.step(a)
        if info["shield_budget_spent"] > 0:
            first = info["shield_budget_spent"]
            break
    assert first is not None
    b = first / r0
    while b * r0 != first:  # B · r(0) equal to the increase, to the last bit
        b = math.nextafter(b, INF if b * r0 < first else 0.0)
    env = gym.make("coalenv/PlatoonShielded-v0", shield_budget=b, gain_table=paper_table)
    base = env.unwrapped
    env.reset(seed=11)
    exhausted, refused = False, 0
    for a in actions:
        r = base.certificate_bounds()
        cur = base.state["topology"]
        _, _, te, tr, info = env.step(a)
        if exhausted:
            assert r[info["topology"]] <= r[cur]
            refused += info["shielded"] and r[a] > r[cur]
        if info["shield_budget_left"] == 0.0:
            exhausted = True
        if te or tr:
            break
    assert exhausted and refused > 0  # the strict rule held, and it had something to refuse


@pytest.mark.parametrize("budget", [0.0, 0.01, 1.0, INF])
def test_states_converge_over_a_long_horizon(paper_table, budget):
    env = gym.make("coalenv/PlatoonShielded-v0", shield_budget=budget, horizon_s=60.0, gain_table=paper_table)
    base = env.unwrapped
    rng = np.random.default_rng(5)
    for seed in range(3):
        env.reset(seed=seed)
        n0 = np.linalg.norm(xi_of(base.state))
        norms = []
        done = False
        while not done:
            _, _, te, tr, _ = env.step(int(rng.integers(0, 8)))
            norms.append(np.linalg.norm(xi_of(base.state)))
            done = te or tr
        assert len(norms) == 60
        assert norms[29] <= 1e-3 * n0 and norms[-1] <= 1e-6 * n0


def test_budget_allows_closed_form():
    assert budget_allows(5.0, 5.0, 0.0, 0.0, 100.0) == (True, 0.0)  # ties keep the paper's rule
    assert budget_allows(5.0, 4.0, 0.25, 0.0, 100.0) == (True, 0.25)  # a decrease spends nothing
    assert budget_allows(5.0, 5.5, 0.0, 0.0, 100.0) == (False, 0.0)
    assert budget_allows(5.0, 5.5, 0.0, 0.01, 100.0) == (True, 0.5)
    assert budget_allows(5.0, 6.0, 0.0, 0.01, 100.0) == (True, 1.0)  # exactly B · r0
    assert budget_allows(5.0, 6.0, 0.5, 0.01, 100.0) == (False, 0.5)  # would pass B · r0
    assert budget_allows(5.0, 5.25, 0.5, 0.01, 100.0) == (True, 0.75)  # a smaller one still fits
    assert budget_allows(5.0, 5.0 + 1e-12, 1.0, 0.01, 100.0) == (False, 1.0)  # spent: strict rule
    assert budget_allows(5.0, 1e300, 0.0, INF, 100.0) == (True, 1e300 - 5.0)
    assert budget_allows(5.0, INF, 0.0, INF, 100.0) == (False, 0.0)  # a dropped topology
    assert budget_allows(5.0, math.nan, 0.0, INF, 100.0) == (False, 0.0)
    assert budget_allows(5.0, 7.0, 0.0, INF, 0.0) == (True, 2.0)  # inf · 0 is not consulted


@given(
    r_now=st.floats(0.0, 1e7),
    r_new=st.floats(0.0, 1e7),
)
def test_budget_zero_is_the_strict_comparison(r_now, r_new):
    assert budget_allows(r_now, r_new, 0.0, 0.0, 1e6) == (r_new <= r_now, 0.0)


@pytest.mark.parametrize("bad", [-0.1, -INF, math.nan, True, False, "0.1", None, [0.1]])
def test_bad_budget_is_rejected_by_name(bad):
    with pytest.raises(ConfigError, match="shield_budget"):
        gym.make("coalenv/PlatoonShielded-v0", shield_budget=bad)
    with pytest.raises(ConfigError, match="shield_budget"):
        check_budget(bad)


def test_budget_values_and_infos(paper_table):
    assert check_budget(0) == 0.0 and check_budget(np.float32(0.5)) == 0.5 and check_budget(INF) == INF
    env = gym.make("coalenv/PlatoonShielded-v0", shield_budget=0.1, gain_table=paper_table)
    _, info0 = env.reset(seed=0)
    base = env.unwrapped
    wrapper = shield_of(env)
    assert base.certificate_bounds()[base.state["topology"]] == info0["shield_r0"] == wrapper.r0
    assert info0["shield_budget_left"] == 0.1 * info0["shield_r0"] == wrapper.budget_left
    _, _, _, _, info1 = env.step(0)
    assert set(info0) == set(info1) and set(SHIELD_INFO_KEYS) <= set(info1)
    for key in SHIELD_INFO_KEYS:
        assert np.ndim(info1[key]) == 0 and isinstance(info1[key], (bool, float))
    assert info1["shield_budget_spent"] + info1["shield_budget_left"] == pytest.approx(0.1 * info1["shield_r0"])
    assert wrapper.budget_spent == info1["shield_budget_spent"]
