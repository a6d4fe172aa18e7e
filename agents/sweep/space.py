"""What a spec crosses: the grid, the seeded random search of a space, the named variants and the
``quick`` section, checked and expanded before any Ray (used by `agents.sweep.spec.load_sweep`).

The search is a plain seeded random search (`sample_space`): the points are drawn before Ray
starts, so every trial is known, validated and given its id up front, and a rerun draws the same
points. Why variants and ``quick``: docs/choices.md ("The scenario suite").
"""

from __future__ import annotations

import difflib
import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from coalenv.errors import ConfigError

from ..common import check_scenario
from .keys import (
    DISTRIBUTIONS,
    ENGINES,
    NAME_VARS,
    SEARCH_KEYS,
    SEARCH_TAG,
    SPEC_KEYS,
    SWEEP_VARS,
    TRIAL_KEYS,
    VARIANT_KEYS,
    check_keys,
    field_path,
    int_in,
)


def merged(a: Mapping[str, Any], b: Mapping[str, Any]) -> dict[str, Any]:
    """``b`` over ``a``, key by key: mappings are merged, anything else (lists too) replaced."""
    out = dict(a)
    for k, v in b.items():
        out[k] = merged(out[k], v) if isinstance(out.get(k), Mapping) and isinstance(v, Mapping) else v
    return out


def apply_quick(src: str, spec: Mapping[str, Any], name_default: str = "sweep") -> dict[str, Any]:
    """The spec with its ``quick`` section merged over it (`merged`: mappings key by key, lists
    and values replaced), named ``NAME-quick`` unless the section names it. A spec without one
    is a `ConfigError`."""
    if "quick" not in spec:
        raise ConfigError(f"{src}: --quick: the spec has no quick section (overrides of a smaller run)")
    quick = check_keys(src, ("quick",), spec["quick"], [k for k in SPEC_KEYS if k != "quick"])
    out = {k: v for k, v in spec.items() if k != "quick"}
    out = merged(out, quick)
    if "name" not in quick:
        out["name"] = f"{spec.get('name', name_default)}-quick"
    return out


def check_variants(src: str, variants: Any, grid: Mapping[str, Any], space: Mapping[str, Any]) -> dict[str, dict]:
    """The spec's ``variants``: names (as in trial ids) mapped to trial overrides, each key a
    ``trial`` key that no grid or search variable sets; swept by ``variant`` exactly when given."""
    swept = "variant" in grid or "variant" in space
    if variants is None:
        if swept:
            where = "grid.variant" if "variant" in grid else "search.space.variant"
            raise ConfigError(f"{src}: {where}: the spec has no variants section to take the names from")
        return {}
    if not isinstance(variants, Mapping) or not variants:
        raise ConfigError(f"{src}: variants: expected a mapping of names to trial overrides but found {variants!r}")
    out = {}
    for name, over in variants.items():
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9._-]+", name):
            raise ConfigError(f"{src}: variants: a name is letters, digits, '.', '_' or '-' but found {name!r}")
        over = check_keys(src, ("variants", name), over, (*TRIAL_KEYS, *VARIANT_KEYS))
        if "only" in over:
            over["only"] = check_only(src, name, over["only"], grid)
        if "note" in over and not isinstance(over["note"], str):
            raise ConfigError(f"{src}: variants.{name}.note: expected a line of text but found {over['note']!r}")
        for key in over:
            if key in grid or key in space:
                where = "grid" if key in grid else "search.space"
                raise ConfigError(f"{src}: variants.{name}.{key}: {where}.{key} sweeps it too; set it in one place")
        out[name] = over
    if not swept:
        raise ConfigError(f"{src}: variants: defined but never used; sweep them with grid.variant: {list(out)}")
    given = grid["variant"] if "variant" in grid else space["variant"][1]
    where = "grid.variant" if "variant" in grid else "search.space.variant.choice"
    for v in given:
        if v not in out:
            near = difflib.get_close_matches(str(v), list(out), n=1)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            raise ConfigError(f"{src}: {where}: unknown variant {v!r}; valid names are {list(out)}{hint}")
    return out


def check_only(src: str, name: str, only: Any, grid: Mapping[str, Any]) -> dict[str, list]:
    """A variant's ``only``: grid variables mapped to the values the variant is crossed with (a
    scenario's name, or one of the grid's values)."""
    where = f"variants.{name}.only"
    only = check_keys(src, ("variants", name, "only"), only, [v for v in grid if v != "variant"])
    if not only:
        raise ConfigError(f"{src}: {where}: expected grid variables mapped to lists of their values")
    for var, values in only.items():
        if not isinstance(values, (list, tuple)) or not values:
            raise ConfigError(f"{src}: {where}.{var}: expected a non-empty list of values but found {values!r}")
        for v in values:
            if var == "scenario":  # any scenario's name: the grid may sweep some of them
                try:
                    check_scenario(v)
                except ConfigError as exc:
                    raise type(exc)(f"{src}: {where}.{var}: {exc}") from None
            elif v not in grid[var]:
                raise ConfigError(f"{src}: {where}.{var}: {v!r} is not one of grid.{var}'s values {grid[var]}")
    return {var: list(values) for var, values in only.items()}


def skipped(variants: Mapping[str, Any], params: Mapping[str, Any]) -> bool:
    """Whether the variant of ``params`` is not crossed with them (its ``only`` leaves them out)."""
    only = (variants.get(params.get("variant")) or {}).get("only") or {}
    return any(params.get(var) not in values for var, values in only.items())


def variant_algo(base: Mapping[str, Any], variants: Mapping[str, Any], params: Mapping[str, Any]) -> Any:
    """The algorithm of the trial of ``params``: swept, else its variant's, else the default."""
    if "algo" in params:
        return params["algo"]
    return (variants.get(params.get("variant")) or {}).get("algo", base.get("algo"))


def with_variant(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """The trial defaults with a variant's overrides: ``platoon`` and ``env`` merged key by key,
    ``hyperparams`` per algorithm, every other key replaced."""
    t = dict(base)
    for k, v in over.items():
        if k in VARIANT_KEYS:
            continue  # which trials the variant has, or a remark: not what they are
        if k in ("platoon", "env") and isinstance(v, Mapping) and isinstance(t.get(k), Mapping):
            t[k] = {**t[k], **v}
        elif k == "hyperparams" and isinstance(v, Mapping) and isinstance(t.get(k), Mapping):
            hp = {a: dict(x) for a, x in t[k].items() if isinstance(x, Mapping)}
            for a, x in v.items():
                hp[a] = {**hp.get(a, {}), **x} if isinstance(x, Mapping) else x
            t[k] = hp
        else:
            t[k] = v
    return t


def check_grid(src: str, grid: Any) -> dict[str, list]:
    grid = check_keys(src, ("grid",), grid, SWEEP_VARS)
    for var, values in grid.items():
        if not isinstance(values, (list, tuple)) or not values:
            raise ConfigError(
                f"{field_path(src, 'grid', var)}: expected a non-empty list of values but found {values!r}"
            )
        grid[var] = values = list(values)
        dup = [v for i, v in enumerate(values) if v in values[:i]]
        if dup:
            raise ConfigError(f"{field_path(src, 'grid', var)}: value {dup[0]!r} is given twice")
    return grid


def check_search(
    src: str, spec: Mapping[str, Any], grid: Mapping[str, Any]
) -> tuple[dict[str, tuple[str, list]], list[dict[str, Any]], list[str]]:
    """The spec's ``search``: its space, its distinct points (``[{}]`` without a search) and notes."""
    if "search" not in spec:
        return {}, [{}], []
    search = check_keys(src, ("search",), spec["search"], SEARCH_KEYS)
    engine = search.get("engine", "random")
    if engine not in ENGINES:
        near = difflib.get_close_matches(str(engine), ENGINES, n=1)
        hint = f"; did you mean {near[0]!r}?" if near else ""
        if engine == "tune":  # sweeps do not run on Ray Tune: docs/choices.md, section 9
            hint = "; sweeps run their trials as Ray tasks, with this seeded random search"
        raise ConfigError(f"{src}: search.engine: expected one of {list(ENGINES)} but found {engine!r}{hint}")
    space = check_space(src, search.get("space"), grid)
    n = int_in(src, ("search", "num_samples"), search.get("num_samples", 1), 1, 100_000)
    seed = int_in(src, ("search", "seed"), search.get("seed", 0), 0)
    drawn = sample_space(space, n, seed)
    samples = [dict(p) for p in dict.fromkeys(tuple(p.items()) for p in drawn)]
    notes = []
    if len(samples) < n:
        notes.append(f"search: {n} samples gave {len(samples)} distinct points; each is run once")
    return space, samples, notes


def check_space(src: str, space: Any, grid: Mapping[str, Any]) -> dict[str, tuple[str, list]]:
    space = check_keys(src, ("search", "space"), space, SWEEP_VARS)
    if not space:
        raise ConfigError(f"{src}: search.space: expected at least one variable to sample")
    out = {}
    for var, d in space.items():
        where = ("search", "space", var)
        if var in grid:
            raise ConfigError(f"{field_path(src, *where)}: {var!r} is in the grid too; sweep it in one of the two")
        if var == "seed":
            raise ConfigError(
                f"{field_path(src, *where)}: seeds are replicates, not a search variable: put them in grid"
            )
        d = check_keys(src, where, d, DISTRIBUTIONS)
        if len(d) != 1:
            raise ConfigError(f"{field_path(src, *where)}: expected one of {list(DISTRIBUTIONS)} but found {sorted(d)}")
        ((dist, args),) = d.items()
        where = (*where, dist)
        if dist == "choice":
            if not isinstance(args, list) or not args:
                raise ConfigError(f"{field_path(src, *where)}: expected a non-empty list but found {args!r}")
        else:
            if not isinstance(args, list) or len(args) != 2:
                raise ConfigError(f"{field_path(src, *where)}: expected [low, high] but found {args!r}")
            if var in NAME_VARS:
                raise ConfigError(f"{field_path(src, *where)}: {var} is a name; sample it with choice")
            lo, hi = args
            if dist == "randint":
                for i, v in enumerate(args):
                    int_in(src, (*where, i), v, -(2**62))
                if lo > hi:
                    raise ConfigError(f"{field_path(src, *where)}: expected low <= high but found {args!r}")
            else:
                for v in args:
                    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                        raise ConfigError(f"{field_path(src, *where)}: expected finite numbers but found {args!r}")
                if not lo < hi:
                    raise ConfigError(f"{field_path(src, *where)}: expected low < high but found {args!r}")
                if dist == "loguniform" and lo <= 0:
                    raise ConfigError(f"{field_path(src, *where)}: expected 0 < low but found {args!r}")
        out[var] = (dist, list(args))
    return out


def sample_space(space: Mapping[str, tuple[str, list]], n: int, seed: int) -> list[dict[str, Any]]:
    """The search: ``n`` independent points of ``space``, drawn from ``SeedSequence([SEARCH_TAG, seed])``.

    A plain random search, the same on every call (so a resumed sweep finds the same trials):
    ``choice`` picks uniformly from its list, ``uniform`` draws from [low, high), ``loguniform``
    draws its logarithm uniformly from [log low, log high), and ``randint`` picks from
    low..high inclusive; the variables are drawn in the order of the space, point after point.
    Floats are rounded to 6 significant digits so that they read back from the result files
    unchanged.
    """
    rng = np.random.default_rng([SEARCH_TAG, int(seed)])
    points = []
    for _ in range(n):
        p: dict[str, Any] = {}
        for var, (dist, args) in space.items():
            if dist == "choice":
                p[var] = args[int(rng.integers(len(args)))]
            elif dist == "randint":
                p[var] = int(rng.integers(args[0], args[1], endpoint=True))
            elif dist == "uniform":
                p[var] = float(f"{rng.uniform(args[0], args[1]):.6g}")
            else:
                p[var] = float(f"{math.exp(rng.uniform(math.log(args[0]), math.log(args[1]))):.6g}")
        points.append(p)
    return points
