"""The validators behind every user input of coalenv: configs, env options, run configs,
hyperparameters, sweep specs and the files they come from.

Each function checks one value, names the field in a one-line error and
returns the value in plain Python form (``float``, ``int``, ``bool``,
``tuple``, ``dict``), so that what is stored, hashed and written to YAML
never holds numpy scalars. The rules (docs/choices.md, "Validation"):

* a bool is never a number (``True`` for a float or an int is refused) and
  a string is never a bool nor a number (``"no"``, ``"0.7"``);
* numpy scalars and arrays are accepted wherever Python numbers and lists
  are (``np.int64(4)``, ``np.float64``, ``np.bool_``, a links array);
* an integer may be written as an integral float (``256.0``, ``1e5``);
* every finite extreme is valid or refused by name: the real fields of the
  platoon and the env lie within [`TINY`, `HUGE`], so that the model, the
  costs, the rewards and the certificate stay finite in float64;
* YAML is read with YAML 1.2's scalars (``1e-3`` is a number; ``yes``,
  ``no``, ``on`` and ``off`` are strings, so refused where a number or a
  bool is expected) and with duplicate keys refused; JSON likewise.

Errors are `ConfigTypeError` (a `TypeError` and a `ValueError`) for a value
of the wrong kind and `ConfigError` (a `ValueError`) for one out of range.
"""

from __future__ import annotations

import difflib
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ConfigError, ConfigTypeError

#: Smallest positive real a platoon or env field takes (s, m, m/s², cost weights).
TINY = 1e-12
#: Largest magnitude of a platoon or env field (far beyond any platoon; keeps every product finite).
HUGE = 1e12
#: Largest ``diverge_bound``: ``B² ≤ 1e200`` leaves 1e100 of headroom for the weights,
#: the period's Gramians, the certificates and ``1 / reward_scale`` (docs/choices.md).
MAX_DIVERGE_BOUND = 1e100
#: Most cars of a platoon.
MAX_CARS = 64
#: Most links of a platoon: 2^16 topologies, each with its own gains and matrices.
MAX_LINKS = 16
#: Most plant steps in one switching period (T) and in the gain ``κ``.
MAX_PERIOD_STEPS = 10**6
MAX_KAPPA_STEPS = 10**9
#: Most plant steps in one episode (at Ts = 10 ms, about 300 years).
MAX_HORIZON_STEPS = 10**12

_REAL_TYPES = (int, float, np.integer, np.floating)


def shown(value: Any, limit: int = 80) -> str:
    """``repr(value)`` on one line, cut to ``limit`` characters."""
    text = " ".join(repr(value).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def is_bool(value: Any) -> bool:
    """Whether ``value`` is a Python or numpy bool."""
    return isinstance(value, (bool, np.bool_))


def is_integer(value: Any) -> bool:
    """Whether ``value`` is a Python or numpy integer (bools are not)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def is_real(value: Any) -> bool:
    """Whether ``value`` is a Python or numpy real number (bools are not)."""
    return isinstance(value, _REAL_TYPES) and not isinstance(value, bool)


def real(
    name: str,
    value: Any,
    low: float = -math.inf,
    high: float = math.inf,
    *,
    low_open: bool = False,
    noun: str = "value",
) -> float:
    """A finite real number in ``[low, high]`` (``(low, high]`` with ``low_open``); ``-0.0`` reads as ``0.0``."""
    if not is_real(value):
        raise ConfigTypeError(f"{name}: expected a number but found {shown(value)}")
    try:
        v = float(value)
    except OverflowError:  # an int beyond float64
        v = math.inf
    if not math.isfinite(v):
        raise ConfigError(f"{name}: expected a finite number but found {shown(value)}")
    if v < low or (low_open and v == low):
        raise ConfigError(f"{name}: expected a {noun} {'>' if low_open else '>='} {low:g} but found {shown(value)}")
    if v > high:
        raise ConfigError(f"{name}: expected a {noun} <= {high:g} but found {shown(value)}")
    return v + 0.0


def positive(name: str, value: Any, high: float = HUGE, *, tiny: float = TINY, noun: str = "value") -> float:
    """A real in ``[tiny, high]``; zero and negatives are reported as "expected a value > 0"."""
    v = real(name, value, 0.0, high, low_open=True, noun=noun)
    if v < tiny:
        raise ConfigError(f"{name}: expected a {noun} >= {tiny:g} but found {shown(value)}")
    return v


def nonneg(name: str, value: Any, high: float = HUGE, *, noun: str = "value") -> float:
    """A real in ``[0, high]``."""
    return real(name, value, 0.0, high, noun=noun)


def integer(name: str, value: Any, low: int | None = None, high: int | None = None) -> int:
    """An integer in ``[low, high]``: a Python or numpy int, or an integral float (``4.0``)."""
    what = "an integer" if low is None else f"an integer >= {low}"
    if is_integer(value):
        v = int(value)
    elif isinstance(value, (float, np.floating)) and not is_bool(value):
        f = float(value)
        if not (math.isfinite(f) and f.is_integer()):
            raise ConfigError(f"{name}: expected {what} but found {shown(value)}")
        v = int(f)
    else:
        raise ConfigTypeError(f"{name}: expected {what} but found {shown(value)}")
    if low is not None and v < low:
        raise ConfigError(f"{name}: expected an integer >= {low} but found {shown(value)}")
    if high is not None and v > high:
        raise ConfigError(f"{name}: expected an integer <= {high} but found {shown(value)}")
    return v


def seed(value: Any, name: str = "seed") -> int | None:
    """A reset seed: None, or an integer >= 0 (numpy integers too; a bool is refused)."""
    return None if value is None else integer(name, value, 0)


def flag(name: str, value: Any) -> bool:
    """A Python or numpy bool; strings (``"no"``) and numbers are refused."""
    if not is_bool(value):
        raise ConfigTypeError(f"{name}: expected true or false but found {shown(value)}")
    return bool(value)


def choice(name: str, value: Any, valid: Sequence[str]) -> str:
    """One of the names ``valid``, with the nearest one suggested."""
    if isinstance(value, str) and value in valid:
        return str(value)
    near = difflib.get_close_matches(value, list(valid), n=1, cutoff=0.5) if isinstance(value, str) else []
    hint = f"; did you mean {near[0]!r}?" if near else ""
    raise ConfigError(f"{name}: expected one of {tuple(valid)} but found {shown(value)}{hint}")


def items(name: str, value: Any, length: int | None = None, what: str = "values") -> tuple:
    """``value`` as a tuple: a list, tuple, numpy array or other ordered sequence (not a string,
    a mapping or a set), of ``length`` items when given."""
    if (
        isinstance(value, (str, bytes, Mapping, set, frozenset))
        or not hasattr(value, "__iter__")
        or (isinstance(value, np.ndarray) and value.ndim == 0)
    ):
        raise ConfigTypeError(f"{name}: expected a sequence of {what} but found {shown(value)}")
    out = tuple(value)
    if length is not None and len(out) != length:
        raise ConfigError(f"{name}: expected {length} {what} but found {len(out)}")
    return out


def mapping(name: str, value: Any, *, none_ok: bool = True) -> dict:
    """A mapping as a dict (None as ``{}`` when ``none_ok``)."""
    if value is None and none_ok:
        return {}
    if not isinstance(value, Mapping):
        raise ConfigTypeError(f"{name}: expected a mapping but found {shown(value)}")
    return dict(value)


def real_array(name: str, value: Any, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """A finite float array (a copy) from numbers, lists of them or a numpy array; bools and strings are refused."""
    if isinstance(value, np.ndarray):
        arr = value
    elif isinstance(value, (str, bytes, Mapping)) or is_bool(value):
        raise ConfigTypeError(f"{name}: expected numbers but found {shown(value)}")
    else:
        try:
            arr = np.asarray(value, dtype=object)
        except ValueError:
            raise ConfigTypeError(f"{name}: expected numbers but found {shown(value)}") from None
    if arr.dtype.kind == "O":
        bad = next((x for x in arr.flat if not is_real(x)), None)
        if bad is not None:
            raise ConfigTypeError(f"{name}: expected numbers but found {shown(bad)}")
    elif arr.dtype.kind not in "iuf":
        raise ConfigTypeError(f"{name}: expected numbers but found {arr.dtype} values {shown(value)}")
    try:
        out = arr.astype(float)
    except OverflowError:  # Python ints beyond float64
        raise ConfigError(f"{name}: expected finite values but found {shown(value)}") from None
    if shape is not None and out.shape != shape:
        raise ConfigError(f"{name}: expected shape {shape} but found {out.shape}")
    if not np.all(np.isfinite(out)):
        raise ConfigError(f"{name}: expected finite values but found {shown(out)}")
    return out + 0.0


def plain(value: Any) -> Any:
    """``value`` with numpy scalars and arrays turned into Python numbers and lists (recursively)."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return [plain(v) for v in value.tolist()] if value.ndim else value.item()
    if isinstance(value, Mapping):
        return {plain(k): plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [plain(v) for v in value]
    if isinstance(value, tuple):
        return tuple(plain(v) for v in value)
    return value


def unknown_keys(data: Mapping[str, Any], valid: Iterable[str]) -> list[str]:
    """The keys of ``data`` not in ``valid``, sorted."""
    ok = set(valid)
    return sorted((k for k in data if k not in ok), key=str)


# --------------------------------------------------------------------------- files


class _DuplicateKey(Exception):
    def __init__(self, key: Any, line: int, first: int) -> None:
        super().__init__(key, line, first)
        self.key, self.line, self.first = key, line, first


def _yaml_loader():
    import re

    import yaml

    class Loader(yaml.SafeLoader):
        """SafeLoader with YAML 1.2 core-schema scalars and duplicate keys refused."""

        def construct_mapping(self, node, deep=False):
            if isinstance(node, yaml.MappingNode):
                seen: dict[Any, int] = {}
                for key_node, _ in node.value:
                    if key_node.tag == "tag:yaml.org,2002:merge":
                        continue
                    key = self.construct_object(key_node, deep=True)
                    try:
                        first = seen.get(key)
                    except TypeError:  # an unhashable key: SafeLoader reports it
                        continue
                    if first is not None:
                        raise _DuplicateKey(key, key_node.start_mark.line + 1, first)
                    seen[key] = key_node.start_mark.line + 1
            return super().construct_mapping(node, deep=deep)

        def construct_yaml_int(self, node):
            text = self.construct_scalar(node)
            if text[:2] in ("0x", "0o"):
                return int(text[2:], 16 if text[1] == "x" else 8)
            return int(text, 10)  # 010 is ten (YAML 1.2), not eight

    Loader.yaml_implicit_resolvers = {}
    for tag, pattern, first in (
        ("bool", r"^(?:true|True|TRUE|false|False|FALSE)$", "tTfF"),
        ("null", r"^(?:~|null|Null|NULL|)$", ["~", "n", "N", ""]),
        ("int", r"^(?:[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+)$", "-+0123456789"),
        (
            "float",
            r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$",
            "-+0123456789.",
        ),
        ("merge", r"^(?:<<)$", "<"),
    ):
        Loader.add_implicit_resolver(f"tag:yaml.org,2002:{tag}", re.compile(pattern), list(first))
    Loader.add_constructor("tag:yaml.org,2002:int", Loader.construct_yaml_int)
    return Loader


_LOADER = None


def load_yaml(text: str, src: str) -> Any:
    """Parse YAML text (YAML 1.2 scalars, duplicate keys refused); errors name ``src``."""
    import yaml

    global _LOADER
    if _LOADER is None:
        _LOADER = _yaml_loader()
    try:
        return yaml.load(text, Loader=_LOADER)  # noqa: S506 - a SafeLoader subclass
    except _DuplicateKey as exc:
        raise ConfigError(
            f"{src}: duplicate key {exc.key!r} at line {exc.line} (first at line {exc.first}); each key may appear once"
        ) from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{src}: not valid YAML ({' '.join(str(exc).split())})") from None


def load_json(text: str, src: str) -> Any:
    """Parse JSON text with duplicate keys refused; errors name ``src``."""

    def pairs(kv: list[tuple[str, Any]]) -> dict:
        out: dict = {}
        for k, v in kv:
            if k in out:
                raise ConfigError(f"{src}: duplicate key {k!r}; each key may appear once")
            out[k] = v
        return out

    try:
        return json.loads(text, object_pairs_hook=pairs)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{src}: not valid JSON ({exc})") from None


CONFIG_SUFFIXES = (".json", ".yml", ".yaml")


def read_mapping(path: str | Path, what: str) -> dict[str, Any]:
    """A ``.json``, ``.yml`` or ``.yaml`` file holding a mapping (of ``what``); errors name the file."""
    p = Path(path)
    if p.suffix not in CONFIG_SUFFIXES:
        raise ConfigError(f"{path}: expected a file ending in one of {CONFIG_SUFFIXES}")
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the file ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file (expected UTF-8 {p.suffix[1:].upper()})") from None
    data = load_yaml(text, str(path)) if p.suffix in (".yml", ".yaml") else load_json(text, str(path))
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of {what} fields but found {type(data).__name__}")
    return data


__all__ = [
    "CONFIG_SUFFIXES",
    "HUGE",
    "MAX_CARS",
    "MAX_DIVERGE_BOUND",
    "MAX_HORIZON_STEPS",
    "MAX_KAPPA_STEPS",
    "MAX_LINKS",
    "MAX_PERIOD_STEPS",
    "TINY",
    "choice",
    "flag",
    "integer",
    "is_bool",
    "is_integer",
    "is_real",
    "items",
    "load_json",
    "load_yaml",
    "mapping",
    "nonneg",
    "plain",
    "positive",
    "read_mapping",
    "real",
    "real_array",
    "seed",
    "shown",
    "unknown_keys",
]
