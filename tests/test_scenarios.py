"""The named scenarios: registry round trips, documentation, checkers, shipped tables."""

import dataclasses
import io
import re
import warnings
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pettingzoo
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test

import coalenv
import coalenv.design
import coalenv.gains
from coalenv import scenarios
from coalenv.config import DESIGN_FIELDS, PlatoonConfig
from coalenv.env import EnvOptions
from coalenv.errors import ConfigError, GainTableError, UnknownScenarioError
from coalenv.gains import DATA_DIR, GainTable, design_gains, fingerprint
from coalenv.scenarios import SCENARIOS

README = Path(__file__).resolve().parents[1] / "README.md"
ALL = list(SCENARIOS.values())
IDS = [s.name for s in ALL]


@pytest.fixture(autouse=True)
def _no_design(monkeypatch):
    """No test here may run the solver: every scenario's table ships (or is re-targeted from one that does)."""

    def refuse(*args, **kwargs):
        raise AssertionError("the design ran")

    monkeypatch.setattr(coalenv.gains, "design_table", refuse)
    monkeypatch.setattr(coalenv.gains, "design_all", refuse)
    monkeypatch.setattr(coalenv.design, "design_all", refuse)


def _check_table_matches_env(env, s):
    assert env.config == s.config and env.options == s.options
    assert env.gain_table.config == s.config and env.gain_table.source == "shipped"


@pytest.mark.parametrize("s", ALL, ids=IDS)
def test_registry_round_trips_through_both_ids(s):
    for key in (s.name, s.tag, s.gym_id, s.pettingzoo_id, s.name.upper()):
        assert scenarios.get(key) is s
    assert s.gym_id == f"coalenv/Platoon-{s.tag}-v0" and s.pettingzoo_id == f"coalenv/PlatoonMA-{s.tag}-v1"
    spec = gym.spec(s.gym_id)
    assert spec.entry_point == "coalenv.env:PlatoonEnv"
    assert spec.kwargs["config"] == s.config
    assert EnvOptions(**spec.kwargs["options"]) == s.options
    env = gym.make(s.gym_id)
    _check_table_matches_env(env.unwrapped, s)
    # the config and options that define the scenario are the env's, and every option that
    # differs from the defaults is one the scenario names
    defaults = dataclasses.asdict(EnvOptions())
    changed = {k for k, v in dataclasses.asdict(env.unwrapped.options).items() if v != defaults[k]}
    assert changed == set(s.env_options)
    pz = pettingzoo.make("parallel", s.pettingzoo_id)
    _check_table_matches_env(pz, s)
    assert pz.possible_agents == [f"car_{i}" for i in range(1, s.config.n_cars + 1)]


def test_scenarios_are_distinct_and_each_differs_from_the_paper():
    paper = scenarios.get("paper")
    assert paper.config == PlatoonConfig.paper() and paper.options == EnvOptions()
    seen = {}
    for s in ALL:
        key = (s.config, s.options)
        assert key not in seen, f"{s.name} repeats {seen.get(key)}"
        seen[key] = s.name
    assert len({s.tag for s in ALL}) == len({s.name for s in ALL}) == len(ALL)


def test_the_listed_scenarios_are_there():
    get = scenarios.get
    assert get("noisy").options.process_noise > 0 and get("noisy").options.measurement_noise > 0
    assert get("brake").options.leader == "brake"
    assert get("lossy").options.link_loss == 0.2 and get("lossy").options.link_burst == 1.0
    assert get("bursty").options.link_loss == 0.2 and get("bursty").options.link_burst > 1
    tau = get("hetero").config.tau
    assert min(tau) == 0.1 and max(tau) == 0.5
    assert get("chain6").config == PlatoonConfig(n_cars=6)
    eight = get("longlink8").config
    assert eight.n_cars == 8 and eight.n_links == 8 and set(coalenv.config.chain_links(8)) < set(eight.links)
    (extra,) = set(eight.links) - set(coalenv.config.chain_links(8))
    assert extra[1] - extra[0] > 1  # a long-range link, not a chain link
    assert get("costly").config.link_cost == pytest.approx(5 * PlatoonConfig.paper().link_cost)


def test_unknown_names_and_wrong_types_are_refused_by_name():
    with pytest.raises(UnknownScenarioError, match=r"scenario: unknown name 'nope'; valid names are \[") as exc:
        scenarios.get("nope")
    assert isinstance(exc.value, ConfigError) and isinstance(exc.value, ValueError)
    for name in SCENARIOS:
        assert repr(name) in str(exc.value)
    with pytest.raises(UnknownScenarioError, match="unknown name 'nope'"):
        scenarios.make("nope")
    with pytest.raises(TypeError, match="scenario: expected a scenario name but found 3"):
        scenarios.get(3)


def test_scenarios_are_frozen_and_their_options_read_only():
    s = scenarios.get("lossy")
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.name = "other"
    with pytest.raises(TypeError):
        s.env_options["link_loss"] = 0.5
    with pytest.raises(ConfigError, match="link_loss"):
        _ = s.replace(env_options={"link_loss": 2.0}).options
    assert hash(s) == hash(scenarios.get("lossy"))


def test_every_scenario_is_documented_in_the_readme_table():
    text = README.read_text()
    section = text.split("\n## Scenarios\n", 1)[1].split("\n## ", 1)[0]
    rows = [r for r in section.splitlines() if r.startswith("| ")]
    for s in ALL:
        assert s.description.strip() and "\n" not in s.description
        (row,) = [r for r in rows if f"`{s.name}`" in r.split("|")[1]]
        assert f"`{s.gym_id}`" in row and f"`{s.pettingzoo_id}`" in row
        if s.table_path is not None:
            assert f"`{s.table_path.name}`" in row
    assert len(rows) == len(ALL) + 1  # the header row, then one per scenario


def test_make_and_make_parallel_merge_overrides_over_the_scenario():
    env = scenarios.make("bursty", link_loss=0.5)
    assert env.unwrapped.options.link_loss == 0.5 and env.unwrapped.options.link_burst == 4.0
    env = scenarios.make("noisy", options={"leader": "sine"})
    opts = env.unwrapped.options
    assert opts.leader == "sine" and opts.process_noise == scenarios.get("noisy").options.process_noise > 0
    pz = scenarios.make_parallel("lossy", reward="local", horizon_s=5.0)
    assert pz.reward_mode == "local" and pz.options.link_loss == 0.2 and pz.options.horizon_s == 5.0
    vec = gym.make_vec("coalenv/Platoon-Lossy-v0", num_envs=3, vectorization_mode="vector_entry_point")
    assert vec.num_envs == 3 and vec.options == scenarios.get("lossy").options
    vec.close()


@pytest.mark.parametrize("s", ALL, ids=IDS)
def test_every_scenario_passes_the_gymnasium_and_pettingzoo_checkers(s):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(scenarios.make(s.name).unwrapped, skip_render_check=True)
    parallel_api_test(scenarios.make_parallel(s.name), num_cycles=5)


def _shipped_files():
    return sorted(DATA_DIR.glob("*.npz"))


@pytest.mark.parametrize("s", ALL, ids=IDS)
def test_every_scenario_table_ships_and_loads_without_a_solver_run(s):
    # the autouse fixture makes any design raise; the cache is an empty temporary folder
    assert s.table_path is not None and s.table_path.parent == DATA_DIR
    table = s.gain_table()
    assert table.source == "shipped" and table.config == s.config
    assert table.fingerprint == fingerprint(s.config, coalenv.DesignOptions())
    assert len(table) + len(table.dropped) == 1 << s.config.n_links
    assert (1 << s.config.n_links) - 1 in table  # the all-links topology (Assumption 1)
    assert not list(coalenv.gains.cache_dir().glob("*"))  # nothing was designed into the cache


def test_every_shipped_file_verifies_and_serves_a_scenario():
    prints = {}
    for path in _shipped_files():
        # the full numpy verification that a shipped load skips, and the checksum it relies on
        table = GainTable.load(path, require_checksum=True)
        assert table.fingerprint not in prints, f"{path.name} repeats {prints.get(table.fingerprint)}"
        prints[table.fingerprint] = path.name
        users = [s.name for s in ALL if s.table_path == path]
        assert users, f"{path.name} serves no scenario"
        assert table.config in [s.config for s in ALL if s.name in users]


def test_scenarios_that_differ_only_outside_the_design_share_one_table(paper_table):
    groups = {}
    for s in ALL:
        design = {k: s.config.to_dict()[k] for k in DESIGN_FIELDS}
        groups.setdefault(repr(design), []).append(s)
    assert len(_shipped_files()) == len(groups)  # one file per distinct design, no copies
    for group in groups.values():
        assert len({s.table_path for s in group}) == 1
    costly, paper = scenarios.get("costly"), scenarios.get("paper")
    assert costly.table_path == paper.table_path
    t = costly.gain_table()
    assert t.config == costly.config and t.config.link_cost == 5 * paper_table.config.link_cost
    assert t.masks == paper_table.masks
    for m, g in t.items():
        for name in ("Kx", "Ku", "L", "P", "Pz"):
            np.testing.assert_array_equal(getattr(g, name), getattr(paper_table[m], name))
    # the env charges the scenario's link cost: one period with every link on
    env = scenarios.make("costly", horizon_s=1.0)
    env.reset(seed=0)
    info = env.step(7)[-1]
    assert info["cost_comm"] == pytest.approx(costly.config.link_cost * 3 * costly.config.period_steps)


def test_a_shipped_file_that_was_changed_is_refused_by_name(tmp_path, monkeypatch):
    hetero = scenarios.get("hetero")
    data = tmp_path / "data"
    data.mkdir()
    bad = data / hetero.table_path.name
    # one gain changed in a well-formed archive (valid zip CRCs): only the checksum can tell
    with zipfile.ZipFile(hetero.table_path) as zin, zipfile.ZipFile(bad, "w") as zout:
        for item in zin.infolist():
            raw = zin.read(item.filename)
            if item.filename == "all_Kx_values.npy":
                buf = io.BytesIO()
                np.save(buf, np.load(io.BytesIO(raw)) * 1.0001)
                raw = buf.getvalue()
            zout.writestr(item, raw)
    monkeypatch.setattr(coalenv.gains, "DATA_DIR", data)
    assert hetero.table_path == bad  # found by the fingerprint in its metadata, which is intact
    with pytest.raises(GainTableError, match=re.escape(str(bad)) + ": fails its checksum"):
        design_gains(hetero.config)
    assert not list(coalenv.gains.cache_dir().glob("*"))  # refused, not designed around


def test_an_unreadable_shipped_file_is_named(tmp_path, monkeypatch):
    data = tmp_path / "data"
    data.mkdir()
    (data / "broken_gains.npz").write_bytes(b"not a zip file")
    monkeypatch.setattr(coalenv.gains, "DATA_DIR", data)
    with pytest.raises(GainTableError, match=r"broken_gains\.npz: unreadable shipped gain table"):
        design_gains(PlatoonConfig.paper())


def test_the_stacked_layout_round_trips_without_the_zeros(tmp_path, paper_table):
    flat = paper_table.save(tmp_path / "flat.npz")
    packed = paper_table.save(tmp_path / "packed.npz", stacked=True)
    n = len(paper_table)
    with np.load(packed) as z:
        assert len(z.files) == 3 + 3 * 5  # meta, masks, fingerprint, and three arrays per gain
        assert z["all_P_shape"].tolist() == [n, 28, 28]
        nonzero = sum(np.count_nonzero(g.P) for _, g in paper_table.items())
        assert z["all_P_values"].shape == (nonzero,) and nonzero < n * 28 * 28  # block structure: zeros left out
        assert z["all_P_nonzero"].shape == (-(-n * 28 * 28 // 8),)  # one bit per entry
    assert packed.stat().st_size < flat.stat().st_size
    a = GainTable.load(flat, PlatoonConfig.paper(), require_checksum=True)
    b = GainTable.load(packed, PlatoonConfig.paper(), require_checksum=True)  # re-verified in numpy
    assert a.fingerprint == b.fingerprint and a.masks == b.masks and a.dropped == b.dropped
    for m, g in a.items():
        h = b[m]
        for name in ("Kx", "Ku", "L", "P", "Pz"):
            np.testing.assert_array_equal(getattr(g, name), getattr(h, name))
        assert (g.beta, g.sigma, g.margins, g.status) == (h.beta, h.sigma, h.margins, h.status)


def test_a_stacked_file_whose_parts_disagree_is_refused(tmp_path, paper_table):
    arrays = coalenv.gains.pack_stack("x", np.stack([g.P for _, g in paper_table.items()]))
    np.testing.assert_array_equal(
        coalenv.gains.unpack_stack("x", arrays), np.stack([g.P for _, g in paper_table.items()])
    )
    arrays["x_values"] = arrays["x_values"][:-1]
    with pytest.raises(ValueError):
        coalenv.gains.unpack_stack("x", arrays)


def test_a_stacked_file_whose_fingerprint_member_disagrees_is_refused(tmp_path, paper_table):
    import json

    from coalenv.stagecache import checksum

    path = paper_table.save(tmp_path / "packed.npz", stacked=True)
    with np.load(path) as z:
        arrays = {k: np.array(z[k]) for k in z.files if k != "meta"}
        meta = json.loads(bytes(z["meta"]).decode())
    assert bytes(arrays["fingerprint"]).decode() == paper_table.fingerprint
    arrays["fingerprint"] = np.frombuffer(b"0" * 32, dtype=np.uint8)
    meta["checksum"] = checksum(arrays, meta)  # a consistent file: only the fingerprint is wrong
    with open(path, "wb") as fh:
        np.savez(fh, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **arrays)
    with pytest.raises(GainTableError, match=re.escape(str(path)) + ": stored fingerprint does not match"):
        GainTable.load(path)


def test_the_registry_is_read_only():
    with pytest.raises(TypeError):
        SCENARIOS["mine"] = scenarios.get("paper").replace(name="mine")
    assert scenarios.names() == list(SCENARIOS)
