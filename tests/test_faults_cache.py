"""Faults in the design cache and gain tables given to envs: each ends in a correct result or a clear error.

Stage entries and cached tables are poisoned in many ways (flipped bytes,
truncation, arrays changed with and without a recomputed checksum, wrong
shapes, missing arrays, metadata of the wrong kind); the design must warn
with a `CacheWarning` that names the file, give the clean design's table,
and leave a healed cache behind. A table made for another config is refused
by every env entry point with a `GainTableError` naming each field.
"""

from __future__ import annotations

import dataclasses
import json
import re
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import coalenv
import coalenv.design.stages
from coalenv import DesignOptions, PlatoonConfig
from coalenv.closedloop import closed_loop_matrix, masked_plant
from coalenv.design import analysis_key, controller_key, observer_key
from coalenv.env import PlatoonEnv
from coalenv.errors import CacheWarning, ConfigTypeError, DesignError, GainTableError
from coalenv.gains import GainTable, cache_path, check_table_matches, design_gains, design_table, stage_cache_dir
from coalenv.model import plant
from coalenv.parallel import PlatoonParallelEnv
from coalenv.stagecache import StageCache, checksum
from coalenv.topology import masks as topology_masks
from coalenv.vector_env import PlatoonVectorEnv

SMALL = PlatoonConfig(n_cars=2)  # two topologies: 0 (no link) and 1 (all links), 0.2 s to design
SERIAL = DesignOptions(processes=1)
ORDINARY, ALL_LINKS = 0, 1


@pytest.fixture(scope="module")
def clean() -> GainTable:
    """The design with no cache at all: what every healed design must give."""
    return design_table(SMALL, SERIAL)


# ----------------------------------------------------------------- helpers
def entry_path(stage: str, mask: int, clean: GainTable) -> Path:
    """The stage-cache file of ``stage`` for ``mask`` (the analysis key is that of the clean gains)."""
    if stage == "controller":
        key = controller_key(SMALL, mask, SERIAL)
    elif stage == "observer":
        key = observer_key(SMALL, mask, SERIAL)
    else:
        g, mk = clean[mask], topology_masks(mask, SMALL)
        p = plant(SMALL)
        a_lam, b_lam = masked_plant(p, mk["A"], mk["B"])
        key = analysis_key(SMALL, mask, closed_loop_matrix(p, a_lam, b_lam, g.Kx, g.Ku, g.L), SERIAL)
    path = StageCache(stage_cache_dir()).path(stage, key)
    assert path.exists(), path
    return path


def read_npz(path: Path) -> tuple[dict[str, np.ndarray], object]:
    with np.load(path, allow_pickle=False) as z:
        return {k: np.array(z[k]) for k in z.files if k != "meta"}, json.loads(bytes(z["meta"]).decode())


def write_npz(path: Path, arrays: dict[str, np.ndarray], meta: object, recompute: bool) -> None:
    """Write an entry back; ``recompute`` gives it a valid checksum (a poisoner who knows the format)."""
    if recompute and isinstance(meta, dict):
        meta["checksum"] = checksum(arrays, meta)
    with open(path, "wb") as fh:
        np.savez(fh, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **arrays)


def _without_checksum(arrays, meta):
    return {k: v for k, v in meta.items() if k != "checksum"}


def edit(path: Path, change, recompute: bool = True) -> None:
    arrays, meta = read_npz(path)
    meta = change(arrays, meta)
    write_npz(path, arrays, meta, recompute)


def flip_data_byte(path: Path, name: str) -> None:
    """Flip one byte inside the stored bytes of array ``name`` (the zip stores them uncompressed)."""
    arrays, _ = read_npz(path)
    data = bytearray(path.read_bytes())
    at = data.find(np.ascontiguousarray(arrays[name]).tobytes())
    assert at >= 0
    data[at + 5] ^= 0x5A
    path.write_bytes(bytes(data))


def assert_same_table(t: GainTable, ref: GainTable) -> None:
    assert t.masks == ref.masks and not t.dropped
    for m, g in ref.items():
        for name in ("Kx", "Ku", "L", "P", "Pz"):
            np.testing.assert_allclose(getattr(t[m], name), getattr(g, name), rtol=1e-9, atol=1e-12)
        assert t[m].beta == pytest.approx(g.beta, rel=1e-9) and t[m].sigma == pytest.approx(g.sigma, abs=1e-12)


def filled_stage_cache() -> None:
    """Design once (stage entries and table cached), then drop the table so the next call designs from the entries."""
    design_gains(SMALL, SERIAL)
    cache_path(SMALL, SERIAL).unlink()


def cache_warnings(record) -> list[str]:
    return [str(w.message) for w in record if issubclass(w.category, CacheWarning)]


def assert_no_cache_warning(fn):
    with warnings.catch_warnings():
        warnings.simplefilter("error", CacheWarning)
        return fn()


# ------------------------------------------------------- stage-entry faults
def _scale(name: str, factor: float):
    def change(arrays, meta):
        arrays[name] = arrays[name] * factor
        return meta

    return change


def _set_meta(name: str, value):
    def change(arrays, meta):
        meta[name] = value
        return meta

    return change


def _drop_array(name: str):
    def change(arrays, meta):
        del arrays[name]
        return meta

    return change


def _cut_column(name: str):
    def change(arrays, meta):
        arrays[name] = arrays[name][:, :-1]
        return meta

    return change


def _nan_entry(name: str):
    def change(arrays, meta):
        arrays[name] = arrays[name].copy()
        arrays[name].flat[0] = np.nan
        return meta

    return change


def _as_int(name: str):
    def change(arrays, meta):
        arrays[name] = np.zeros(arrays[name].shape, dtype=np.int64)
        return meta

    return change


MAIN_ARRAY = {"controller": "K", "observer": "L", "analysis": "P"}

# (case, poison(path, stage), text the warning must contain): every one with a stage entry of each stage
FILE_FAULTS = {
    "flipped data byte": (lambda p, s: flip_data_byte(p, MAIN_ARRAY[s]), ""),
    "truncated": (lambda p, s: p.write_bytes(p.read_bytes()[: p.stat().st_size // 2]), "unreadable"),
    "empty file": (lambda p, s: p.write_bytes(b""), "unreadable"),
    "not a zip": (lambda p, s: p.write_bytes(b"junk" * 100), "unreadable"),
    "array changed, old checksum": (
        lambda p, s: edit(p, _scale(MAIN_ARRAY[s], 1.0 + 1e-12), recompute=False),
        "fails its checksum",
    ),
    "no checksum": (
        lambda p, s: edit(p, _without_checksum, False),
        "no checksum",
    ),
    "metadata is a list": (lambda p, s: edit(p, lambda a, m: [m], recompute=False), "unreadable"),
    "another problem's key": (lambda p, s: edit(p, _set_meta("key", "0" * 32)), "another problem"),
    "wrong shape": (lambda p, s: edit(p, _cut_column(MAIN_ARRAY[s])), "shape"),
    "missing array": (lambda p, s: edit(p, _drop_array(MAIN_ARRAY[s])), "has no array"),
    "not finite": (lambda p, s: edit(p, _nan_entry(MAIN_ARRAY[s])), "not finite"),
    "integer array": (lambda p, s: edit(p, _as_int(MAIN_ARRAY[s])), "dtype"),
    "no solver status": (lambda p, s: edit(p, lambda a, m: {k: v for k, v in m.items() if k != "status"}), "status"),
}

# gains that parse, have the right shapes and a valid checksum, but fail the numpy verification
UNVERIFIABLE = {
    "controller": _scale("K", 60.0),  # unstable ideal loop, Theorem 1 violated
    "observer": _set_meta("beta", 0.5),  # Theorem 2's rate too small for L
    "analysis": _scale("P", 0.5),  # 𝔸ᵀP𝔸 - P + Q_Λ no longer negative definite
}


def _heal_and_check(path: Path, clean: GainTable, must_say: str) -> None:
    with pytest.warns(CacheWarning) as rec:
        table = design_gains(SMALL, SERIAL)
    said = [m for m in cache_warnings(rec) if str(path) in m]
    assert said, cache_warnings(rec)
    assert must_say in said[0] and "\n" not in said[0]
    assert_same_table(table, clean)
    # the stage cache is healed: a design from it alone reads every entry, with no warning
    cache_path(SMALL, SERIAL).unlink()
    again = assert_no_cache_warning(lambda: design_gains(SMALL, SERIAL))
    assert_same_table(again, clean)
    assert all(src == "cache" for g in again.gains.values() for src in g.sources.values())
    # and the table it cached loads, with no warning
    cached = assert_no_cache_warning(lambda: design_gains(SMALL, SERIAL))
    assert cached.source == "cache"
    assert_same_table(cached, clean)


@pytest.mark.parametrize("mask", [ORDINARY, ALL_LINKS], ids=["ordinary", "all-links"])
@pytest.mark.parametrize("stage", ["controller", "observer", "analysis"])
@pytest.mark.parametrize("fault", list(FILE_FAULTS))
def test_a_broken_stage_entry_is_discarded_resolved_and_rewritten(fault, stage, mask, clean):
    filled_stage_cache()
    path = entry_path(stage, mask, clean)
    poison, must_say = FILE_FAULTS[fault]
    poison(path, stage)
    _heal_and_check(path, clean, must_say)


@pytest.mark.parametrize("mask", [ORDINARY, ALL_LINKS], ids=["ordinary", "all-links"])
@pytest.mark.parametrize("stage", list(UNVERIFIABLE))
def test_a_stage_entry_whose_gains_fail_verification_is_resolved(stage, mask, clean):
    """Valid checksum, valid shapes, but the numbers certify nothing: never a dropped topology."""
    filled_stage_cache()
    path = entry_path(stage, mask, clean)
    edit(path, UNVERIFIABLE[stage])
    _heal_and_check(path, clean, "fail")


def test_only_the_poisoned_entry_is_named(clean):
    filled_stage_cache()
    bad = entry_path("observer", ALL_LINKS, clean)
    edit(bad, UNVERIFIABLE["observer"])
    with pytest.warns(CacheWarning) as rec:
        design_gains(SMALL, SERIAL)
    (msg,) = cache_warnings(rec)
    assert str(bad) in msg and "topology 1" in msg
    assert str(entry_path("controller", ALL_LINKS, clean)) not in msg


def test_a_parallel_design_reports_the_healed_entry_in_the_caller(clean):
    """Workers run in spawned processes; their warnings come back to the caller."""
    par = DesignOptions(processes=2)
    design_gains(SMALL, par)
    cache_path(SMALL, par).unlink()
    path = StageCache(stage_cache_dir()).path("controller", controller_key(SMALL, ORDINARY, par))
    edit(path, UNVERIFIABLE["controller"])
    with pytest.warns(CacheWarning, match=re.escape(str(path))):
        table = design_gains(SMALL, par)
    assert_same_table(table, clean)


# ------------------------------------------------------- real drops stay drops
def _observer_fails_for(mask: int, monkeypatch) -> None:
    real = coalenv.design.stages.design_observer

    def observer(config, m, options):
        if m == mask:
            return "PrimalInfeasible", None, np.nan, np.nan, 0.0
        return real(config, m, options)

    monkeypatch.setattr(coalenv.design.stages, "design_observer", observer)


def test_a_real_failure_is_still_dropped_with_its_reason_and_blames_no_cache(monkeypatch, clean):
    filled_stage_cache()
    entry_path("observer", ORDINARY, clean).unlink()  # the controller entry stays cached
    _observer_fails_for(ORDINARY, monkeypatch)
    table = assert_no_cache_warning(lambda: design_gains(SMALL, SERIAL))
    assert table.masks == [ALL_LINKS] and table.dropped == {ORDINARY: "observer: solver status PrimalInfeasible"}
    assert cache_path(SMALL, SERIAL).exists()  # a deterministic drop is cached
    assert design_gains(SMALL, SERIAL).dropped == table.dropped


def test_a_real_failure_of_the_all_links_topology_is_still_a_design_error(monkeypatch):
    _observer_fails_for(ALL_LINKS, monkeypatch)
    with pytest.raises(DesignError, match=r"mask 1\) failed, so Assumption 1 cannot be met: observer: solver status"):
        design_gains(SMALL, SERIAL)


def test_a_table_with_a_solver_crash_is_not_cached(monkeypatch, clean):
    real = coalenv.design.stages.design_observer

    def crashing(config, m, options):
        if m == ORDINARY:
            raise MemoryError("solver ran out of memory")
        return real(config, m, options)

    monkeypatch.setattr(coalenv.design.stages, "design_observer", crashing)
    with pytest.warns(CacheWarning, match="not caching the gain table .*solver raised"):
        table = design_gains(SMALL, SERIAL)
    assert ORDINARY in table.dropped and "MemoryError" in table.dropped[ORDINARY]
    assert not cache_path(SMALL, SERIAL).exists()
    monkeypatch.setattr(coalenv.design.stages, "design_observer", real)
    assert_same_table(assert_no_cache_warning(lambda: design_gains(SMALL, SERIAL)), clean)
    assert cache_path(SMALL, SERIAL).exists()


# ------------------------------------------------------- cached-table faults
def _table_meta(change):
    return lambda path: edit(path, lambda a, m: change(m), recompute=True)


def _drop_topology_as_an_older_coalenv_did(path: Path) -> None:
    def change(arrays, meta):
        for name in [k for k in arrays if k.startswith("t0_")]:
            del arrays[name]
        del meta["topologies"]["0"]
        meta["dropped"]["0"] = "controller: solver error KeyError: 'K'"
        del meta["checksum"]
        return meta

    edit(path, change, recompute=False)


TABLE_FAULTS = {
    "garbage": (lambda p: p.write_bytes(b"garbage"), "corrupt or truncated"),
    "truncated": (lambda p: p.write_bytes(p.read_bytes()[:-100]), "corrupt or truncated"),
    "flipped data byte": (lambda p: flip_data_byte(p, "t1_P"), ""),
    "metadata is a list": (lambda p: edit(p, lambda a, m: [m], recompute=False), "not a mapping"),
    "topologies is a list": (_table_meta(lambda m: {**m, "topologies": list(m["topologies"])}), "topologies"),
    "a topology entry is a string": (_table_meta(lambda m: {**m, "topologies": {"0": "x", "1": "y"}}), "topology 0"),
    "an array is missing": (lambda p: edit(p, _drop_array("t0_Kx")), "corrupt or truncated"),
    "array changed, old checksum": (lambda p: edit(p, _scale("t1_Kx", 1.0 + 1e-12), False), "fails its checksum"),
    "unverifiable, valid checksum": (lambda p: edit(p, _scale("t1_Kx", 60.0)), "fails verification"),
    "fingerprint changed": (_table_meta(lambda m: {**m, "fingerprint": "0" * 32}), "fingerprint"),
    "no checksum (older coalenv)": (
        lambda p: edit(p, _without_checksum, False),
        "no checksum",
    ),
    "degraded, no checksum (older coalenv)": (_drop_topology_as_an_older_coalenv_did, "no checksum"),
}


@pytest.mark.parametrize("fault", list(TABLE_FAULTS))
def test_a_corrupt_cached_table_is_rebuilt_with_a_warning(fault, clean):
    design_gains(SMALL, SERIAL)
    path = cache_path(SMALL, SERIAL)
    poison, must_say = TABLE_FAULTS[fault]
    poison(path)
    with pytest.warns(CacheWarning) as rec:
        table = design_gains(SMALL, SERIAL)
    said = [m for m in cache_warnings(rec) if str(path) in m]
    assert said and must_say in said[0] and "\n" not in said[0], cache_warnings(rec)
    assert table.source == "designed"
    assert_same_table(table, clean)
    cached = assert_no_cache_warning(lambda: design_gains(SMALL, SERIAL))
    assert cached.source == "cache"
    assert_same_table(cached, clean)


@pytest.mark.parametrize(
    "fault",
    [f for f in TABLE_FAULTS if "no checksum" not in f],  # a hand-given older file still loads
)
def test_loading_a_corrupt_table_file_is_a_gain_table_error_naming_it(fault, tmp_path, clean):
    path = clean.save(tmp_path / "table.npz")
    TABLE_FAULTS[fault][0](path)
    with pytest.raises(GainTableError) as exc:
        GainTable.load(path)
    assert str(exc.value).startswith(f"{path}: ") and "\n" not in str(exc.value)


def test_tables_carry_a_checksum_and_an_older_file_still_loads(tmp_path, clean, paper_table):
    path = clean.save(tmp_path / "table.npz")
    _, meta = read_npz(path)
    assert len(meta["checksum"]) == 64
    assert_same_table(GainTable.load(path, SMALL, require_checksum=True), clean)
    GainTable.load(coalenv.gains.SHIPPED_PATH, require_checksum=True)  # the shipped table has one
    edit(path, _without_checksum, recompute=False)
    assert_same_table(GainTable.load(path, SMALL), clean)
    with pytest.raises(GainTableError, match=re.escape(f"{path}: has no checksum")):
        GainTable.load(path, require_checksum=True)


# ------------------------------------------------------- table ↔ config
def _single(cfg, table):
    return PlatoonEnv(config=cfg, gain_table=table)


def _gym(cfg, table):
    return gym.make("coalenv/Platoon-v0", config=cfg, gain_table=table)


def _vector(cfg, table):
    return PlatoonVectorEnv(num_envs=2, config=cfg, gain_table=table)


def _gym_vector(cfg, table):
    return gym.make_vec("coalenv/Platoon-v0", num_envs=2, vectorization_mode="vector_entry_point",
                        config=cfg, gain_table=table)  # fmt: skip


def _parallel(cfg, table):
    return PlatoonParallelEnv(config=cfg, gain_table=table)


def _parallel_fn(cfg, table):
    return coalenv.parallel_env(config=cfg, gain_table=table)


def _shield(cfg, table):
    return gym.make("coalenv/PlatoonShielded-v0", config=cfg, gain_table=table)


ENTRY_POINTS = {
    "PlatoonEnv": _single,
    "gym.make": _gym,
    "PlatoonVectorEnv": _vector,
    "gym.make_vec": _gym_vector,
    "PlatoonParallelEnv": _parallel,
    "coalenv.parallel_env": _parallel_fn,
    "PlatoonShielded-v0": _shield,
}

#: One other value for every field of PlatoonConfig (N = 2); the env must refuse each.
OTHER = {
    "n_cars": 3,
    "tau": 0.2,
    "headway": 0.5,
    "ts": 0.02,
    "links": (),
    "q_x": 2.0,
    "r": 0.2,
    "q_e": 0.2,
    "link_cost": 5.0,
    "kappa_steps": 50,
    "period_steps": 50,
    "observer_p_block": ((2.0, 0.0, 0.0), (0.0, 2.0, 0.0), (0.0, 0.0, 2.0)),
    "omega_bound_state": (5.0, 10.0, 15.0),  # a bound the design does not read: refused all the same
    "omega_bound_input": 50.0,
}
NOT_DESIGNED = ("link_cost", "kappa_steps", "period_steps", "omega_bound_state")


def test_every_config_field_has_a_mismatch_case():
    assert set(OTHER) == {f.name for f in dataclasses.fields(PlatoonConfig)}


@pytest.mark.parametrize("field", list(OTHER))
@pytest.mark.parametrize("entry", list(ENTRY_POINTS))
def test_an_env_refuses_a_table_made_for_another_config(entry, field, clean):
    cfg = PlatoonConfig(n_cars=3) if field == "n_cars" else SMALL.replace(**{field: OTHER[field]})
    with pytest.raises(GainTableError) as exc:
        ENTRY_POINTS[entry](cfg, clean)
    msg = str(exc.value)
    assert msg.startswith("gain_table: made for another config: ") and "\n" not in msg
    table_value = clean.config.to_dict()[field]
    env_value = cfg.to_dict()[field]
    assert f"{field} is {table_value!r} in the table but {env_value!r} in the env's config" in msg
    assert ("with_config" in msg) == (field in NOT_DESIGNED)


def test_the_issue_example_is_refused_and_with_config_charges_the_env_cost(paper_table):
    with pytest.raises(GainTableError, match=r"link_cost is 2\.4 in the table but 5\.0 in the env's config"):
        PlatoonEnv(config=PlatoonConfig(link_cost=5.0), gain_table=paper_table)
    cfg = PlatoonConfig(link_cost=5.0)
    env = PlatoonEnv(config=cfg, gain_table=paper_table.with_config(cfg))
    env.reset(seed=0)
    info = env.step(7)[-1]
    assert info["cost_comm"] == pytest.approx(5.0 * 3 * 100)  # c |Λ| T with the env's c


def test_with_config_gives_the_env_period(clean):
    with pytest.raises(GainTableError, match=r"period_steps is 100 in the table but 50"):
        PlatoonEnv(config=SMALL.replace(period_steps=50), gain_table=clean)
    cfg = SMALL.replace(period_steps=50)
    env = PlatoonEnv(config=cfg, gain_table=clean.with_config(cfg))
    env.reset(seed=0)
    steps, done = 0, False
    while not done:
        _, _, te, tr, info = env.step(1)
        steps += 1
        done = te or tr
        assert info["cost_comm"] == pytest.approx(2.4 * 50)
    assert steps == 40 == env.n_decisions and env.state["k"] == 40 * 50


def test_with_config_refuses_design_fields_by_name(clean):
    with pytest.raises(GainTableError, match=r"^with_config: .*headway is 0\.7 in the table but 0\.5 in config$"):
        clean.with_config(SMALL.replace(headway=0.5))
    with pytest.raises(ConfigTypeError, match="^config: expected a PlatoonConfig"):
        clean.with_config({"n_cars": 2})


def test_an_env_without_config_takes_the_tables(clean):
    env = PlatoonEnv(gain_table=clean)
    assert env.config == SMALL and env.action_space.n == 2
    with pytest.raises(ConfigTypeError, match="^gain_table: expected a GainTable but found str"):
        PlatoonEnv(gain_table="table.npz")
    check_table_matches(clean, SMALL)  # equal configs pass


def test_loading_a_table_file_for_another_config_names_the_field(tmp_path, clean):
    path = clean.save(tmp_path / "t.npz")
    with pytest.raises(
        GainTableError, match=r"made for another config .*: q_e is 0\.1 in the file but 0\.2 in the config asked for"
    ):
        GainTable.load(path, SMALL.replace(q_e=0.2))
    with pytest.raises(GainTableError, match=r"scale is 1000\.0 in the file but 10\.0 in the options asked for"):
        GainTable.load(path, SMALL, DesignOptions(scale=10.0))
    # a file's costs and period yield to the config it is loaded for (what `coalenv reproduce --table` runs)
    loaded = GainTable.load(path, SMALL.replace(link_cost=5.0, period_steps=50))
    assert loaded.config.link_cost == 5.0 and loaded.config.period_steps == 50
    PlatoonEnv(config=SMALL.replace(link_cost=5.0, period_steps=50), gain_table=loaded)


def test_reproduce_with_a_table_for_another_config_is_one_line_naming_the_field(tmp_path, capsys, paper_table):
    from coalenv.cli import main

    table = paper_table.save(tmp_path / "t.npz")
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"tau": 0.2}))
    assert main(["reproduce", "--table", str(table), "--config", str(cfg)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("coalenv reproduce: error: ") and "\n" not in err
    assert (
        str(table) in err
        and "tau is [0.1, 0.1, 0.1, 0.1] in the file but [0.2, 0.2, 0.2, 0.2] in the config asked for" in err
    )
