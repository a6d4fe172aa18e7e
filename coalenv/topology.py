"""Topologies (subsets of links), coalitions and the structure masks ``M_Λ``.

A topology is indexed by the bitmask of its enabled links: bit ``l`` is set
when link ``l`` (in the order of ``config.links``) is on.  For the paper's
chain, link 0 = {car 1, car 2}.  Coalitions are the connected components of
the cars under the enabled links.
"""

from __future__ import annotations

import numpy as np

from .config import PlatoonConfig
from .errors import ConfigError

#: The paper's names for N = 4 on the chain (Table 1): name -> link bitmask.
PAPER_NAMES: dict[str, int] = {
    "Λ0": 0b000,
    "Λ1": 0b001,
    "Λ2": 0b010,
    "Λ3": 0b100,
    "Λ4": 0b011,
    "Λ5": 0b101,
    "Λ6": 0b110,
    "Λ7": 0b111,
}
_MASK_TO_NAME = {m: n for n, m in PAPER_NAMES.items()}


def n_topologies(config: PlatoonConfig) -> int:
    return 1 << config.n_links


def links_of(mask: int, config: PlatoonConfig) -> tuple[tuple[int, int], ...]:
    """The enabled links (1-based car pairs) of topology ``mask``."""
    check_mask(mask, config)
    assert config.links is not None
    return tuple(p for k, p in enumerate(config.links) if mask >> k & 1)


def n_links_on(mask: int) -> int:
    return int(mask).bit_count()


def check_mask(mask: int, config: PlatoonConfig) -> int:
    n = n_topologies(config)
    if isinstance(mask, bool) or not isinstance(mask, (int, np.integer)) or not 0 <= mask < n:
        raise ConfigError(f"topology: expected a link bitmask in [0, {n}) but found {mask!r}")
    return int(mask)


def mask_to_action(masks, action_format: str, n_links: int):
    """The action of ``action_format`` that asks for the link bitmask(s) ``masks``: the mask
    itself (``"discrete"``: an int, or an int64 array for an array of masks) or its bits,
    link 0 first (``"multibinary"``: int8, one more axis of length ``n_links``)."""
    m = np.asarray(masks, dtype=np.int64)
    if action_format == "discrete":
        return int(m) if m.ndim == 0 else m
    return ((m[..., None] >> np.arange(n_links)) & 1).astype(np.int8)


def coalition_labels(mask: int, config: PlatoonConfig) -> np.ndarray:
    """Label per car (0-based array of length N): cars share a label iff connected.

    Labels are the smallest 0-based car index of each coalition.
    """
    n = config.n_cars
    parent = list(range(n))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, j in links_of(mask, config):
        ri, rj = find(i - 1), find(j - 1)
        if ri != rj:
            parent[max(ri, rj)] = min(ri, rj)
    return np.array([find(i) for i in range(n)], dtype=np.int64)


def coalitions(mask: int, config: PlatoonConfig) -> list[tuple[int, ...]]:
    """Coalitions of topology ``mask`` as sorted tuples of 1-based car numbers."""
    lab = coalition_labels(mask, config)
    groups: dict[int, list[int]] = {}
    for car, g in enumerate(lab):
        groups.setdefault(int(g), []).append(car + 1)
    return [tuple(v) for _, v in sorted(groups.items())]


def paper_name(mask: int, config: PlatoonConfig | None = None) -> str:
    """The paper's name Λ0..Λ7 (N = 4 chain), else ``"mask<bits>"``."""
    if config is None or (config.n_cars == 4 and config.links == ((1, 2), (2, 3), (3, 4))):
        if mask in _MASK_TO_NAME:
            return _MASK_TO_NAME[mask]
    return f"mask{mask:0{max(1, config.n_links if config else 3)}b}"


def structure_mask(mask: int, config: PlatoonConfig, row_owner: np.ndarray, col_owner: np.ndarray) -> np.ndarray:
    """Boolean ``M_Λ`` pattern: entry (r, c) may be nonzero iff its owners share a coalition."""
    lab = coalition_labels(mask, config)
    return lab[np.asarray(row_owner)][:, None] == lab[np.asarray(col_owner)][None, :]


def owners(config: PlatoonConfig) -> dict[str, np.ndarray]:
    """Owner car (0-based) of every variable of every vector the design uses.

    Keys: ``x`` (3N), ``u`` (N), ``y`` (2N), ``z = [x; u]`` (4N) and
    ``xi = [x; u; e]`` (7N).
    """
    n = config.n_cars
    ox = np.repeat(np.arange(n), 3)
    ou = np.arange(n)
    oy = np.repeat(np.arange(n), 2)
    return {
        "x": ox,
        "u": ou,
        "y": oy,
        "z": np.concatenate([ox, ou]),
        "xi": np.concatenate([ox, ou, ox]),
    }


def masks(mask: int, config: PlatoonConfig) -> dict[str, np.ndarray]:
    """All structure masks of topology ``mask`` for the shapes the design uses.

    ``A`` (x×x), ``B`` (x×u), ``Kx`` (u×x), ``Ku`` (u×u), ``L`` (x×y),
    ``W`` (z×z), ``Y`` (u×z), ``P`` (ξ×ξ).
    """
    o = owners(config)

    def m(r: str, c: str) -> np.ndarray:
        return structure_mask(mask, config, o[r], o[c])

    return {
        "A": m("x", "x"),
        "B": m("x", "u"),
        "Kx": m("u", "x"),
        "Ku": m("u", "u"),
        "L": m("x", "y"),
        "W": m("z", "z"),
        "Y": m("u", "z"),
        "P": m("xi", "xi"),
    }
