"""`GainTable`: the certified gains of every topology, and its file format.

Every table carries a fingerprint of the config fields and design options
that shape it (`fingerprint`), and a sha256 checksum of its arrays and
metadata; `GainTable.load` checks both and re-verifies every topology in
numpy unless told not to. The fingerprint covers the design only, so one
table serves configs that differ in ``link_cost``, ``kappa_steps`` or
``period_steps``; an env given a table checks that the table's config equals
its own in every field (`check_table_matches`), and `GainTable.with_config`
re-targets a table explicitly (docs/choices.md, "A gain table and the env's
config"). Where a table comes from (shipped, cached or designed) is
`coalenv.gains`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .atomic import write_npz
from .config import DESIGN_FIELDS, DESIGN_VERSION, DesignOptions, PlatoonConfig
from .design import TopologyGains, verify_topology
from .errors import ConfigTypeError, GainTableError, UnknownNameError, VerificationError
from .stagecache import checksum
from .topology import n_links_on, n_topologies, paper_name

FORMAT_VERSION = 1
_ARRAYS = ("Kx", "Ku", "L", "P", "Pz")


def fingerprint(config: PlatoonConfig, options: DesignOptions) -> str:
    """A hash of everything that changes a designed gain table.

    Not ``link_cost``, ``kappa_steps``, ``period_steps`` or the Δd, Δv bounds
    of ``omega_bound_state``: the design does not read them.
    """
    from .lmi import DEFAULT_SETTINGS, FALLBACK_SETTINGS, STAGE_SETTINGS

    cfg = config.to_dict()
    payload = {
        "solver": {"clarabel": DEFAULT_SETTINGS, "stages": STAGE_SETTINGS, "fallbacks": list(FALLBACK_SETTINGS)},
        "design_version": DESIGN_VERSION,
        "config": {k: cfg[k] for k in DESIGN_FIELDS},
        # only the acceleration bound enters E ω (no car depends on another's Δd, Δv)
        "omega_bound_state_used": cfg["omega_bound_state"][2],
        "options": options.solver_dict(),
    }
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:32]


@dataclass
class GainTable:
    """Per-topology certified gains, keyed by link bitmask.

    ``table[mask]`` is a `TopologyGains` (``Kx, Ku, L, P, Pz, beta, sigma``,
    ``status``, ``margins``); ``table.items()`` yields every topology that
    passed; ``table.dropped`` maps each failed topology to its reason (the
    ``str()`` of its `coalenv.design.DesignFailure`, one line).
    """

    config: PlatoonConfig
    options: DesignOptions
    gains: dict[int, TopologyGains]
    dropped: dict[int, str] = field(default_factory=dict)
    design_time: float = 0.0
    source: str = "designed"

    @property
    def fingerprint(self) -> str:
        return fingerprint(self.config, self.options)

    def __getitem__(self, mask: int) -> TopologyGains:
        try:
            return self.gains[int(mask)]
        except KeyError:
            if int(mask) in self.dropped:
                raise UnknownNameError(f"topology {mask} was dropped: {self.dropped[int(mask)]}") from None
            raise UnknownNameError(f"topology {mask} is not in this table (valid: {list(self.gains)})") from None

    def __contains__(self, mask: object) -> bool:
        return mask in self.gains

    def __len__(self) -> int:
        return len(self.gains)

    def items(self) -> Iterator[tuple[int, TopologyGains]]:
        return iter(self.gains.items())

    @property
    def masks(self) -> list[int]:
        return list(self.gains)

    def with_config(self, config: PlatoonConfig) -> GainTable:
        """This table for ``config``, which may differ from ``self.config`` only where the design does not read.

        Those fields are ``link_cost``, ``kappa_steps``, ``period_steps`` and
        the Δd, Δv bounds of ``omega_bound_state``: the gains are the same, the
        env charges and switches as ``config`` says.  Any other difference is
        a `GainTableError` naming the fields.
        """
        if not isinstance(config, PlatoonConfig):
            raise ConfigTypeError(f"config: expected a PlatoonConfig but found {type(config).__name__}")
        if fingerprint(config, self.options) != self.fingerprint:
            diff = config_differences(self.config, config, design_only=True, ours="the table", theirs="config")
            why = diff or "its fingerprint differs"
            raise GainTableError(f"with_config: the table was made for another config: {why}")
        return dataclasses.replace(self, config=config, gains=dict(self.gains), dropped=dict(self.dropped))

    # ------------------------------------------------------------------ I/O
    def save(self, path: str | Path, *, stacked: bool = False) -> Path:
        """Write the table to ``path`` (an ``.npz``).

        ``stacked=True`` stores each gain once for all topologies, without its
        exact zeros (`pack_stack`), instead of five arrays per topology: 256
        topologies of N = 8 then take 3.9 MB instead of 10 MB, in 18 arrays
        instead of 1281 (numpy parses a header per array). The shipped scenario
        tables are stacked (``benchmarks/scenario_tables.py``); `load` reads
        either layout.
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays: dict[str, np.ndarray] = {}
        meta_top = {}
        if stacked:
            masks = sorted(self.gains)
            arrays["masks"] = np.array(masks, dtype=np.int64)
            # the fingerprint on its own, so that `shipped_tables` need not parse the whole metadata
            arrays["fingerprint"] = np.frombuffer(self.fingerprint.encode(), dtype=np.uint8)
            for name in _ARRAYS:
                arrays.update(pack_stack(f"all_{name}", np.stack([getattr(self.gains[m], name) for m in masks])))
        for mask, g in self.gains.items():
            if not stacked:
                for name in _ARRAYS:
                    arrays[f"t{mask}_{name}"] = getattr(g, name)
            meta_top[str(mask)] = {
                "beta": g.beta,
                "sigma": g.sigma,
                "status": g.status,
                "margins": g.margins,
                "time": g.time,
                "sources": g.sources,
            }
        meta = {
            "format_version": FORMAT_VERSION,
            "fingerprint": self.fingerprint,
            "config": self.config.to_dict(),
            "options": self.options.solver_dict(),
            "topologies": meta_top,
            "dropped": {str(k): v for k, v in self.dropped.items()},
            "design_time": self.design_time,
        }
        meta = json.loads(json.dumps(meta))
        meta["checksum"] = checksum(arrays, meta)
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
        return write_npz(path, **arrays)

    @classmethod
    def load(
        cls,
        path: str | Path,
        config: PlatoonConfig | None = None,
        options: DesignOptions | None = None,
        verify: bool = True,
        *,
        require_checksum: bool = False,
    ) -> GainTable:
        """Load a table; with ``config`` (and ``options``) check it was made for them.

        The file's checksum is checked when it has one (files written before
        checksums existed have none; ``require_checksum=True`` refuses them).
        With ``config`` the returned table is ``table.with_config(config)``:
        the file's design fields must match, the rest comes from ``config``.
        Every problem is a one-line `GainTableError` that names the file.
        """
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(bytes(z["meta"]).decode())
                _check_meta(path, meta)
                if meta.get("format_version") != FORMAT_VERSION:
                    raise GainTableError(
                        f"{path}: expected format version {FORMAT_VERSION} but found {meta.get('format_version')}"
                    )
                arrays = {k: z[k] for k in z.files if k != "meta"}  # each read is a fresh array: no copy
            if "checksum" in meta:
                if meta["checksum"] != checksum(arrays, meta):
                    raise GainTableError(f"{path}: fails its checksum (the file was changed after it was written)")
            elif require_checksum:
                raise GainTableError(f"{path}: has no checksum (written by an older coalenv)")
            file_cfg = PlatoonConfig.from_dict(meta["config"])
            file_opt = DesignOptions.from_dict(meta["options"])
            gains = {}
            n_top = 1 << file_cfg.n_links
            row = stacks = None
            if "masks" in arrays:  # the stacked layout (see save)
                row = {int(m): i for i, m in enumerate(arrays["masks"])}
                stacks = {n: unpack_stack(f"all_{n}", arrays) for n in _ARRAYS}
            for key, tm in meta["topologies"].items():
                mask = int(key)
                if not 0 <= mask < n_top:
                    raise GainTableError(f"{path}: topology {mask} is outside [0, {n_top})")
                if not isinstance(tm, dict):
                    raise GainTableError(f"{path}: topology {mask}: expected a mapping but found {tm!r}")
                if row is None:
                    arr = {n: np.array(arrays[f"t{mask}_{n}"], dtype=float) for n in _ARRAYS}
                else:  # views into one array per gain
                    arr = {n: stacks[n][row[mask]] for n in _ARRAYS}
                gains[mask] = TopologyGains(
                    mask=mask,
                    beta=float(tm["beta"]),
                    sigma=float(tm["sigma"]),
                    status=dict(tm["status"]),
                    margins={k: float(v) for k, v in tm["margins"].items()},
                    time=float(tm["time"]),
                    sources={k: str(v) for k, v in tm.get("sources", {}).items()},
                    **arr,
                )
            dropped = {int(k): str(v) for k, v in meta["dropped"].items()}
        except GainTableError:
            raise
        except FileNotFoundError:
            raise GainTableError(f"{path}: no such gain-table file") from None
        except (OSError, EOFError, KeyError, ValueError, TypeError, AttributeError, zipfile.BadZipFile) as exc:
            why = str(exc)
            if "pickle" in why:  # numpy's advice to unpickle does not apply: never done here
                why = "not a numpy .npz archive"
            raise GainTableError(f"{path}: corrupt or truncated gain table ({type(exc).__name__}: {why})") from None
        table = cls(file_cfg, file_opt, dict(sorted(gains.items())), dropped, meta.get("design_time", 0.0), str(path))
        stored = [meta.get("fingerprint")]
        if "fingerprint" in arrays:
            stored.append(bytes(arrays["fingerprint"]).decode(errors="replace"))
        if any(fp != table.fingerprint for fp in stored):
            raise GainTableError(f"{path}: stored fingerprint does not match its own contents")
        if config is not None:
            opts = options if options is not None else file_opt
            if fingerprint(config, opts) != table.fingerprint:
                diff = config_differences(
                    file_cfg, config, design_only=True, ours="the file", theirs="the config asked for"
                )
                if options is not None and options.solver_dict() != file_opt.solver_dict():
                    a, b = file_opt.solver_dict(), options.solver_dict()
                    diff = "; ".join(
                        ([diff] if diff else [])
                        + [
                            f"{k} is {a[k]!r} in the file but {b[k]!r} in the options asked for"
                            for k in a
                            if a[k] != b[k]
                        ]
                    )
                raise GainTableError(
                    f"{path}: made for another config or design options: "
                    f"{diff or 'another design version or solver settings'}"
                )
            table = table.with_config(config)
        if verify:
            for mask, g in table.gains.items():
                try:
                    verify_topology(table.config, g, structured_p=table.options.analysis != "lyapunov")
                except VerificationError as exc:
                    raise GainTableError(f"{path}: topology {mask} fails verification: {exc}") from None
        return table

    # --------------------------------------------------------------- report
    def report(self) -> str:
        """A plain-text design report: per topology status, margins, β, σ, time."""
        cfg = self.config
        lines = [
            f"design report: N={cfg.n_cars}, {cfg.n_links} links, "
            f"{len(self.gains)}/{n_topologies(cfg)} topologies certified "
            f"(fingerprint {self.fingerprint}, source {self.source})",
            f"{'mask':>5} {'name':>6} {'links':>5} {'status (ctrl/obs/ana)':<34} "
            f"{'m_ctrl':>9} {'m_obs':>9} {'m_ana':>9} {'1-rad':>9} {'beta':>9} {'sigma':>10} {'time':>6} {'src':>5}",
        ]
        for mask in range(n_topologies(cfg)):
            name = paper_name(mask, cfg)
            if mask in self.gains:
                g = self.gains[mask]
                st = "/".join(g.status.get(k, "?") for k in ("controller", "observer", "analysis"))
                m = g.margins
                lines.append(
                    f"{mask:>5} {name:>6} {n_links_on(mask):>5} {st:<34} "
                    f"{m['controller']:>9.2e} {m['observer']:>9.2e} {m['analysis']:>9.2e} "
                    f"{m['radius']:>9.2e} {g.beta:>9.6f} {g.sigma:>10.3e} {g.time:>5.2f}s {_source_tag(g):>5}"
                )
            else:
                lines.append(f"{mask:>5} {name:>6} {n_links_on(mask):>5} DROPPED: {self.dropped.get(mask, '?')}")
        lines.append(f"total design time {self.design_time:.2f} s")
        lines.append(
            "src: per problem (controller, observer, analysis) s = solved, c = from the design cache; "
            "=M: shares the design of mask M (same coalitions)"
        )
        return "\n".join(lines)


def pack_stack(name: str, stack: np.ndarray) -> dict[str, np.ndarray]:
    """``stack`` as three arrays: ``<name>_shape``, ``<name>_nonzero`` (its nonzero pattern, bit-packed)
    and ``<name>_values`` (its nonzero entries in C order); `unpack_stack` inverts it."""
    nonzero = stack != 0
    return {
        f"{name}_shape": np.array(stack.shape, dtype=np.int64),
        f"{name}_nonzero": np.packbits(nonzero, axis=None),
        f"{name}_values": np.ascontiguousarray(stack[nonzero], dtype=float),
    }


def unpack_stack(name: str, arrays: dict[str, np.ndarray]) -> np.ndarray:
    """The float array that `pack_stack` stored under ``name`` (a `ValueError` if the parts disagree)."""
    shape = tuple(int(v) for v in arrays[f"{name}_shape"])
    size = int(np.prod(shape))
    nonzero = np.unpackbits(arrays[f"{name}_nonzero"], count=size).view(bool).reshape(shape)
    out = np.zeros(shape)
    out[nonzero] = arrays[f"{name}_values"]  # a ValueError unless there is one value per nonzero entry
    return out


def _source_tag(g: TopologyGains) -> str:
    vals = [g.sources.get(k, "?") for k in ("controller", "observer", "analysis")]
    if vals[0].startswith("shared:"):
        return "=" + vals[0].split(":", 1)[1]
    return "".join(v[0] for v in vals)


def _check_meta(path: Path, meta: object) -> None:
    """The parts of a table's metadata that must be mappings are mappings (else a `GainTableError`)."""
    if not isinstance(meta, dict):
        raise GainTableError(f"{path}: corrupt gain table (its metadata is a {type(meta).__name__}, not a mapping)")
    for name in ("config", "options", "topologies", "dropped"):
        if not isinstance(meta.get(name), dict):
            raise GainTableError(f"{path}: corrupt gain table (meta[{name!r}] is missing or not a mapping)")


def config_differences(
    a: PlatoonConfig, b: PlatoonConfig, *, design_only: bool = False, ours: str = "a", theirs: str = "b"
) -> str:
    """The fields in which two configs differ, as ``"name is A in <ours> but B in <theirs>; ..."`` ("" if none).

    ``design_only`` lists only the fields the design reads (`DESIGN_FIELDS`
    and the acceleration bound of ``omega_bound_state``).
    """
    da, db = a.to_dict(), b.to_dict()
    names = [f.name for f in dataclasses.fields(PlatoonConfig)]
    out = []
    for name in names:
        va, vb = da[name], db[name]
        if design_only and name not in DESIGN_FIELDS:
            if name != "omega_bound_state":
                continue
            va, vb = va[2], vb[2]
            name = "omega_bound_state[2]"
        if va != vb:
            out.append(f"{name} is {va!r} in {ours} but {vb!r} in {theirs}")
    return "; ".join(out)


def check_table_matches(table: GainTable, config: PlatoonConfig, what: str = "gain_table") -> None:
    """Refuse a table whose config differs from ``config`` in any field, naming each one.

    Every env that is given a table calls this at construction: the
    simulation reads ``link_cost``, ``kappa_steps``, ``period_steps``, the
    weights, ``ts`` and the plant from the table's config, and the env reads
    them from its own, so the two must be the same config.  A table designed
    for a config that differs only in ``link_cost``, ``kappa_steps`` or
    ``period_steps`` is re-targeted by ``table.with_config(config)``.
    Raises `GainTableError` (a `ValueError`), or `ConfigTypeError` when
    ``table`` is not a `GainTable`.
    """
    if not isinstance(table, GainTable):
        raise ConfigTypeError(f"{what}: expected a GainTable but found {type(table).__name__}")
    if table.config == config:
        return
    diff = config_differences(table.config, config, ours="the table", theirs="the env's config")
    hint = (
        "table.with_config(config) re-targets it (the gains are the same)"
        if fingerprint(config, table.options) == table.fingerprint
        else "design_gains(config) designs the right one"
    )
    raise GainTableError(f"{what}: made for another config: {diff}; {hint}")


__all__ = [
    "FORMAT_VERSION",
    "GainTable",
    "check_table_matches",
    "config_differences",
    "fingerprint",
    "pack_stack",
    "unpack_stack",
]
