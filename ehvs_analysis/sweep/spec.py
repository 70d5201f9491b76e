"""A sweep specification: a TOML file read with `tomllib`, validated before anything runs.

Shape (every key but ``[set]``, ``[vary]`` and ``block_size`` required)::

    scenario = "torque-step"            # a name of SCENARIOS
    controllers = ["pid", "adaptive-dsc"]
    samples = 5000                      # plants drawn; each is run with every controller
    seed = 9173
    method = "sobol"                    # "random" | "sobol" | "lhs" | "grid" | "saltelli"
    block_size = 64                     # samples per committed block (default 64)

    [set]                               # fixed overrides: the --set keys and value syntax
    "scenario.torque_steps" = "0:-0.7,1.0:-1.2"

    [vary."plant.bulk_modulus_pa"]
    dist = "uniform"                    # see DISTRIBUTIONS
    low = 2.45e8
    high = 4.55e8

Keys of ``[set]`` and ``[vary]`` are the ``--set`` keys (``plant.*``, ``scenario.*``,
``sim.*``, ``dsc.*``, ``pid.*``, ``adaptive.*``, ``kalman.*``, ``model.*``) and each
value goes through the same conversion as ``--set KEY=VALUE`` (`apply_overrides`), so
the file and the command line mean the same thing. A number is passed as its
shortest round-trip text (``repr``), so a row's value re-typed on the command line
gives the same bits.

A ``[vary]`` table takes ``dist`` and that distribution's keys (`DISTRIBUTIONS`);
``low``/``high`` truncate the normal and lognormal ones; ``levels`` sets the points of
``method = "grid"``; ``format`` turns the drawn number into the value of a field that
is not a number, e.g. ``format = "0:-0.7,1.0:{}"`` for ``scenario.torque_steps`` (the
column then holds that text, and ``KEY:value`` the number).

``method = "saltelli"`` is the pick-freeze design of variance-based sensitivity
(`sampling.saltelli_points`): ``samples`` = (d + 2) N rows for d varied keys, N base
points (a power of 2 balances the Sobol sequence it is drawn from).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Union, get_args, get_origin

from ..controllers import CONTROLLERS
from ..errors import EhvsError, SpecError
from ..fields import field_types
from ..model.scenarios import SCENARIOS
from ..overrides import SECTIONS, apply_overrides, parse_override
from ..run import RunConfig

__all__ = ["DEFAULT_BLOCK_SIZE", "DISTRIBUTIONS", "METHODS", "SpecError", "SweepSpec", "Vary",
           "load_spec", "parse_spec"]

METHODS = ("random", "sobol", "lhs", "grid", "saltelli")
DISTRIBUTIONS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "uniform": (("low", "high"), ()),
    "loguniform": (("low", "high"), ()),
    "normal": (("mean", "std"), ("low", "high")),
    "lognormal": (("median", "sigma"), ("low", "high")),
    "choice": (("values",), ("weights",)),
}
"""Each distribution's (required, optional) keys; ``levels`` and ``format`` go with any."""
TOP_KEYS = ("scenario", "controllers", "samples", "seed", "method", "block_size", "set", "vary")
MAX_SAMPLES = 100_000_000
MAX_BLOCK = 100_000
DEFAULT_BLOCK_SIZE = 64
"""Samples a block where a spec names no ``block_size``."""



@dataclass(frozen=True)
class Vary:
    """One varied ``--set`` key and its distribution (the keys as in the file)."""

    key: str
    dist: str
    low: float | None = None
    high: float | None = None
    mean: float | None = None
    std: float | None = None
    median: float | None = None
    sigma: float | None = None
    values: tuple[Any, ...] | None = None
    weights: tuple[float, ...] | None = None
    levels: int | None = None
    format: str | None = None
    integer: bool = False
    """The field is an integer (e.g. ``scenario.seed``): uniform draws low..high inclusive."""

    def to_dict(self) -> dict[str, Any]:
        """The non-default keys, JSON-ready."""
        d = {k: v for k, v in dataclasses.asdict(self).items()
             if v is not None and k not in ("key", "integer")}
        for k in ("values", "weights"):
            if k in d:
                d[k] = list(d[k])
        return d

    def text(self, value: Any) -> str:
        """The ``--set`` value text for a drawn ``value`` (shortest round-trip for floats)."""
        if self.format is not None:
            return self.format.format(repr(float(value)))
        if self.integer:
            return str(int(value))
        if isinstance(value, str):
            return value
        return repr(float(value))


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep: what to run, what is fixed, what varies and how it is drawn."""

    scenario: str
    controllers: tuple[str, ...]
    samples: int
    seed: int
    method: str
    fixed: tuple[tuple[str, str], ...] = ()
    """``(key, --set value text)`` of ``[set]``, in file order."""
    vary: tuple[Vary, ...] = ()
    block_size: int = DEFAULT_BLOCK_SIZE

    def to_dict(self) -> dict[str, Any]:
        """The specification as plain JSON (what the hash covers)."""
        return {
            "scenario": self.scenario, "controllers": list(self.controllers),
            "samples": self.samples, "seed": self.seed, "method": self.method,
            "block_size": self.block_size, "set": dict(self.fixed),
            "vary": {v.key: v.to_dict() for v in self.vary},
        }

    @property
    def hash(self) -> str:
        """SHA-256 of the canonical JSON of `to_dict` (comments and layout do not count)."""
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()

    @property
    def runs(self) -> int:
        """Rows of the sweep: samples x controllers."""
        return self.samples * len(self.controllers)

    def applies(self, key: str, controller: str) -> bool:
        """Whether ``key`` reaches ``controller`` (a gains section it does not have does not)."""
        section = key.partition(".")[0]
        if section in ("scenario", "plant", "sim"):
            return True
        return section in {f.name for f in dataclasses.fields(CONTROLLERS[controller])}

    def set_items(self, controller: str, values: dict[str, str] | None = None) -> list[str]:
        """The ``KEY=VALUE`` items that make a row of ``controller`` (fixed, then varied)."""
        items = [f"{k}={v}" for k, v in self.fixed if self.applies(k, controller)]
        for key, text in (values or {}).items():
            if self.applies(key, controller):
                items.append(f"{key}={text}")
        return items

    def config(self, controller: str, values: dict[str, str] | None = None) -> RunConfig:
        """The run configuration of one row: ``ehvs simulate`` with `set_items` as ``--set``."""
        base = RunConfig(scenario=SCENARIOS[self.scenario], controller=CONTROLLERS[controller]())
        return apply_overrides(base, self.set_items(controller, values))


def _field_type(key: str) -> set[type]:
    section, _, name = key.partition(".")
    hint = field_types(SECTIONS[section])[name]
    return set(get_args(hint)) if get_origin(hint) in (Union, types.UnionType) else {hint}


def _number(where: str, value: Any, *, integer: bool = False, positive: bool = False) -> Any:
    ok = isinstance(value, int if integer else int | float) and not isinstance(value, bool)
    if not ok or (not integer and not math.isfinite(value)) or (positive and value <= 0):
        what = "an integer" if integer else "a finite number"
        raise SpecError(f"{where} = {value!r}; allowed: {what}{' > 0' if positive else ''}")
    return value


def _set_text(where: str, value: Any) -> str:
    if isinstance(value, bool) or not isinstance(value, str | int | float):
        raise SpecError(f"{where} = {value!r}; allowed: a number or a string in --set syntax, "
                        'e.g. "0:-0.7,1.0:-1.2" for a step profile')
    if isinstance(value, float):
        return repr(value)
    return str(value)


def _parse_vary(key: str, table: Any, method: str) -> Vary:
    where = f'[vary."{key}"]'
    if not isinstance(table, dict):
        raise SpecError(f"{where} is a {type(table).__name__}; allowed: a table with dist = ...")
    dist = table.get("dist")
    if not isinstance(dist, str) or dist not in DISTRIBUTIONS:
        raise SpecError(f"{where} dist = {dist!r}; allowed: {', '.join(DISTRIBUTIONS)}")
    required, optional = DISTRIBUTIONS[dist]
    allowed = ("dist", *required, *optional, "levels", "format")
    for k in table:
        if k not in allowed:
            raise SpecError(f"{where}: unknown key {k!r} for dist = {dist!r}; allowed: "
                            f"{', '.join(allowed)}")
    for k in required:
        if k not in table:
            raise SpecError(f"{where}: dist = {dist!r} needs {k!r}; required: "
                            f"{', '.join(required)}")
    kinds = _field_type(key)
    integer = int in kinds and float not in kinds
    numeric = bool(kinds & {int, float})
    fmt = table.get("format")
    if fmt is not None:
        if not isinstance(fmt, str) or fmt.count("{}") != 1 or "{" in fmt.replace("{}", ""):
            raise SpecError(f"{where} format = {fmt!r}; allowed: a text with one {{}} where the "
                            'number goes, e.g. "0:-0.7,1.0:{}"')
        if dist == "choice":
            raise SpecError(f"{where}: format goes with a numeric dist; allowed for choice: "
                            "the values as --set texts")
    elif not numeric and dist != "choice":
        raise SpecError(f"{where}: {key} is not a number; allowed: dist = \"choice\" with its "
                        'values, or format = "...{}..." to place the number in its text')
    kw: dict[str, Any] = {}
    for k in ("low", "high", "mean", "std", "median", "sigma"):
        if k in table:
            kw[k] = float(_number(f"{where} {k}", table[k],
                                  positive=k in ("std", "sigma", "median")))
    if dist == "choice":
        values = table["values"]
        if not isinstance(values, list) or not values:
            raise SpecError(f"{where} values = {values!r}; allowed: a non-empty list")
        kw["values"] = tuple(_set_text(f"{where} values", v) if not isinstance(v, int | float)
                             or isinstance(v, bool) else v for v in values)
        if integer and not all(isinstance(v, int) and not isinstance(v, bool) for v in values):
            raise SpecError(f"{where} values = {values!r}; allowed: integers ({key} is one)")
        if "weights" in table:
            w = table["weights"]
            if (not isinstance(w, list) or len(w) != len(values)
                    or not all(isinstance(x, int | float) and not isinstance(x, bool)
                               and math.isfinite(x) and x >= 0 for x in w) or sum(w) <= 0):
                raise SpecError(f"{where} weights = {w!r}; allowed: {len(values)} numbers >= 0, "
                                "not all 0")
            kw["weights"] = tuple(float(x) for x in w)
    lo, hi = kw.get("low"), kw.get("high")
    if lo is not None and hi is not None and not lo < hi:
        raise SpecError(f"{where} low = {lo:g} is not below high = {hi:g}; allowed: low < high")
    if dist in ("loguniform",) and lo is not None and lo <= 0:
        raise SpecError(f"{where} low = {lo:g}; allowed: low > 0 for a loguniform")
    if dist == "lognormal" and lo is not None and lo <= 0:
        raise SpecError(f"{where} low = {lo:g}; allowed: low > 0 for a lognormal (or no low)")
    if dist in ("normal", "lognormal"):
        # A truncation that leaves (almost) nothing of the distribution.
        from scipy.special import ndtr

        m, s = ((kw["mean"], kw["std"]) if dist == "normal"
                else (math.log(kw["median"]), kw["sigma"]))
        za = -math.inf if lo is None else ((lo if dist == "normal" else math.log(lo)) - m) / s
        zb = math.inf if hi is None else ((hi if dist == "normal" else math.log(hi)) - m) / s
        if float(ndtr(zb) - ndtr(za)) < 1e-12:
            raise SpecError(f"{where}: low/high keep no probability of the {dist}; allowed: "
                            "bounds around the bulk of it")
    if integer and dist not in ("uniform", "choice"):
        raise SpecError(f"{where}: {key} is an integer; allowed: dist = \"uniform\" (low..high "
                        "inclusive) or \"choice\"")
    if integer and dist == "uniform":  # a choice's values were checked above
        for k in ("low", "high"):
            if not float(kw[k]).is_integer():
                raise SpecError(f"{where} {k} = {kw[k]!r}; allowed: an integer ({key} is one)")
    if "levels" in table:
        kw["levels"] = _number(f"{where} levels", table["levels"], integer=True, positive=True)
        if method != "grid":
            raise SpecError(f"{where} levels goes with method = \"grid\"; allowed: drop it, or "
                            "method = \"grid\"")
    if method == "grid":
        if dist == "choice":
            if kw.get("levels", len(kw["values"])) != len(kw["values"]):
                raise SpecError(f"{where} levels = {kw['levels']}: a choice's grid has its "
                                f"{len(kw['values'])} values; allowed: drop levels")
            kw["levels"] = len(kw["values"])
        elif "levels" not in kw:
            raise SpecError(f"{where}: method = \"grid\" needs levels (points from low to high)")
        if dist in ("normal", "lognormal") and (lo is None or hi is None) and kw["levels"] > 1:
            raise SpecError(f"{where}: a grid over a {dist} needs low and high (its ends)")
    return Vary(key=key, dist=dist, format=fmt, integer=integer, **kw)


def parse_spec(data: dict[str, Any], where: str = "spec") -> SweepSpec:
    """Validate a parsed TOML document; raise `SpecError` (one line) on the first problem.

    Every fixed and varied key is checked against each controller it applies to, at
    the ends of its range (or each choice), so that a bad value fails here, not
    thousands of runs later.
    """
    for k in data:
        if k not in TOP_KEYS:
            raise SpecError(f"{where}: unknown key {k!r}; allowed: {', '.join(TOP_KEYS)}")
    for k in ("scenario", "controllers", "samples", "seed", "method"):
        if k not in data:
            raise SpecError(f"{where}: {k!r} is missing; required: scenario, controllers, "
                            "samples, seed, method")
    scenario = data["scenario"]
    if not isinstance(scenario, str) or scenario not in SCENARIOS:
        raise SpecError(f"{where}: scenario = {scenario!r}; allowed: {', '.join(SCENARIOS)}")
    ctrls = data["controllers"]
    if (not isinstance(ctrls, list) or not ctrls
            or not all(isinstance(c, str) and c in CONTROLLERS for c in ctrls)
            or len(set(ctrls)) != len(ctrls)):
        raise SpecError(f"{where}: controllers = {ctrls!r}; allowed: a list of distinct names "
                        f"of {', '.join(CONTROLLERS)}")
    method = data["method"]
    if not isinstance(method, str) or method not in METHODS:
        raise SpecError(f"{where}: method = {method!r}; allowed: {', '.join(METHODS)}")
    samples = _number(f"{where}: samples", data["samples"], integer=True, positive=True)
    if samples > MAX_SAMPLES:
        raise SpecError(f"{where}: samples = {samples}; allowed: at most {MAX_SAMPLES:.0e}")
    seed = _number(f"{where}: seed", data["seed"], integer=True)
    if seed < 0:
        raise SpecError(f"{where}: seed = {seed}; allowed: an integer >= 0")
    block = _number(f"{where}: block_size", data.get("block_size", DEFAULT_BLOCK_SIZE), integer=True,
                    positive=True)
    if block > MAX_BLOCK:
        raise SpecError(f"{where}: block_size = {block}; allowed: at most {MAX_BLOCK}")
    fixed_t = data.get("set", {})
    vary_t = data.get("vary", {})
    for name, t in (("set", fixed_t), ("vary", vary_t)):
        if not isinstance(t, dict):
            raise SpecError(f"{where}: {name} is a {type(t).__name__}; allowed: a table [{name}]")
    fixed = []
    for key, value in fixed_t.items():
        text = _set_text(f'{where}: [set] "{key}"', value)
        _check_key(where, "set", key)
        fixed.append((key, text))
    vary = []
    for key, table in vary_t.items():
        _check_key(where, "vary", key)
        if key in fixed_t:
            raise SpecError(f'{where}: "{key}" is both in [set] and [vary]; allowed: one of them')
        vary.append(_parse_vary(key, table, method))
    spec = SweepSpec(scenario=scenario, controllers=tuple(ctrls), samples=samples, seed=seed,
                     method=method, fixed=tuple(fixed), vary=tuple(vary), block_size=block)
    if method == "grid":
        points = math.prod(v.levels or 1 for v in vary)
        if samples != points:
            raise SpecError(f"{where}: samples = {samples} but the grid has {points} points "
                            "(the product of the levels); allowed: samples = the product")
    if method == "saltelli":
        group = len(vary) + 2
        if not vary or samples % group or samples // group < 2:
            raise SpecError(f"{where}: samples = {samples} with method = \"saltelli\" and "
                            f"{len(vary)} varied keys; allowed: (d + 2) N = {group} N rows, "
                            f"N >= 2 base points (e.g. {group * 1024}), at least one [vary]")
    _check_reach(spec, where)
    return spec


def _check_key(where: str, table: str, key: str) -> None:
    try:
        parse_override(f"{key}=0")
    except EhvsError as exc:
        msg = str(exc).split(": ", 1)[-1]
        raise SpecError(f'{where}: [{table}] "{key}": {msg}') from None
    if key.startswith("scenario.name"):
        raise SpecError(f'{where}: [{table}] "{key}": the scenario name names the run; allowed: '
                        "the scenario key")


def _probe_values(v: Vary) -> list[Any]:
    if v.dist == "choice":
        return list(v.values or ())
    if v.dist in ("uniform", "loguniform"):
        return [v.low, v.high]
    if v.dist == "normal":
        return [x for x in (v.low, v.mean, v.high) if x is not None]
    return [x for x in (v.low, v.median, v.high) if x is not None]


def _check_reach(spec: SweepSpec, where: str) -> None:
    """Each key reaches a controller; the fixed set and each range's ends make valid runs."""
    for key in [k for k, _ in spec.fixed] + [v.key for v in spec.vary]:
        if not any(spec.applies(key, c) for c in spec.controllers):
            raise SpecError(f'{where}: "{key}" reaches none of {", ".join(spec.controllers)}; '
                            "allowed: a section one of them has")
    for c in spec.controllers:
        try:
            spec.config(c)
        except EhvsError as exc:
            raise SpecError(f"{where}: [set] with {c}: {exc}") from None
        for v in spec.vary:
            if not spec.applies(v.key, c):
                continue
            for x in _probe_values(v):
                try:
                    spec.config(c, {v.key: v.text(x)})
                except EhvsError as exc:
                    raise SpecError(f'{where}: [vary."{v.key}"] at {v.text(x)} with {c}: '
                                    f"{exc}") from None


def load_spec(path: str | Path) -> SweepSpec:
    """Read and validate a sweep specification file (TOML)."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise SpecError(f"{p}: cannot read: {exc.strerror or exc}") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise SpecError(f"{p}: not a TOML file: {str(exc).splitlines()[0]}") from None
    return parse_spec(data, str(p))
