"""A sweep block's runs checked and packed as arrays, without a `RunConfig` per row.

`pack_block` turns a block's drawn values (`sampling.draw`) into the engine's inputs
(`_kernels.RunInputs`, `Profiles`, `SegmentStarts`, `Noise`) for every row (sample x
controller) whose configuration is valid, and names the reason of each row that is not,
with the arrays equal, element for element, to `simulation.pack_runs` of the rows'
configurations (`SweepSpec.config`, what ``ehvs simulate --set ...`` builds).

How, per controller: the varied keys split into *array keys* and the others. An array
key is a number (no ``format``) in a field whose check is a range (`Range`, the tables
the dataclasses check themselves with: ``plant.*``, ``model.*``, the gains sections'
``RANGES``, ``scenario.duration_s``, the noise levels, ``scenario.seed``, ``sim.*``), or
a ``format`` that places the number as the value of one step of
``scenario.reference_steps`` or ``scenario.torque_steps`` (``"0:-0.7,1.0:{}"``). The
samples are grouped by the texts of the other keys (none: one group); each group's
configuration is built once (`SweepSpec.config`) and packed once, and its rows are the
packed row with the array keys written into their columns by the code one
configuration goes through (`Controller.pack_into`, `coefficients_into`,
`substeps_of`). The range checks and the checks across fields that an array key
reaches (PID gains all 0, ``max_substep_s`` above the sample time, a duration that is
no whole number of samples, a step after the end) run on the columns (`in_range`);
a row they refuse is built alone through `SweepSpec.config`, which gives its one-line
reason (the same text as ``ehvs simulate --set ...``), so the check on the columns
only decides which rows take that path. Keys of no range (a choice of texts, a
profile's text, ``adaptive.torque_min_nm``) cost one configuration per distinct text.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np

from .._kernels import N_CPARAMS, N_PC, OMEGA_LIMIT_RAD_S, Noise, Profiles, RunInputs, SegmentStarts
from ..controllers import CONTROLLERS, all_zero
from ..errors import EhvsError
from ..model.params import PLANT_RANGES, Range, coefficients_into
from ..model.scenarios import TORQUE_LIMIT_NM, Scenario
from ..overrides import SECTIONS
from ..run import MAX_SAMPLES, MAX_SUBSTEPS, RunConfig, substeps_of
from ..segments import segment_starts
from ..simulation import noise_of, pack_runs
from .spec import SweepSpec, Vary

__all__ = ["PackedBlock", "array_key", "pack_block"]

PROFILES = {"scenario.reference_steps": ("ref", OMEGA_LIMIT_RAD_S),
            "scenario.torque_steps": ("tq", TORQUE_LIMIT_NM)}
"""The profile fields a ``format`` may place a number in: their `Profiles` prefix and the
largest magnitude of a step's value (`Scenario`'s check)."""


@dataclass(frozen=True)
class PackedBlock:
    """What `pack_block` returns."""

    slots: np.ndarray
    """The block rows (``sample_in_block * controllers + controller``) that run, in order:
    row ``i`` of the inputs is block row ``slots[i]``."""
    inputs: tuple[RunInputs, Profiles, SegmentStarts, Noise]
    """The engine's inputs (`simulation.pack_runs` layout)."""
    invalid: dict[int, str]
    """Block row -> the one-line reason its configuration is refused."""


def _range(key: str) -> Range | None:
    section, _, name = key.partition(".")
    if section in ("plant", "model"):
        return PLANT_RANGES.get(name)
    return getattr(SECTIONS.get(section), "RANGES", {}).get(name)


def _profile_slot(v: Vary) -> int | None:
    """The step index whose value ``v.format`` is, if it is a value and nothing else."""
    if v.key not in PROFILES or v.format is None:
        return None
    parts = v.format.split(",")
    where = [i for i, p in enumerate(parts) if "{}" in p]
    bits = parts[where[0]].split(":") if len(where) == 1 else []
    if len(bits) != 2 or bits[1].strip() != "{}":
        return None
    try:
        float(bits[0])
    except ValueError:
        return None
    return where[0]


def array_key(v: Vary, values: np.ndarray) -> bool:
    """Whether ``v`` is an array key (module docstring) for these drawn values."""
    if values.dtype.kind not in "fi":
        return False
    if v.format is not None:
        return _profile_slot(v) is not None
    return v.key == "scenario.seed" or _range(v.key) is not None


@dataclass
class _Part:
    """Rows packed together (one group, or one row built alone), `pack_runs` layout."""

    rows: np.ndarray
    runs: RunInputs
    prof: Profiles
    segs: SegmentStarts
    seed: np.ndarray  # int64 (k,): the scenario's noise seed
    std: np.ndarray  # (k, 2): its omega and pressure noise levels

    def take(self, keep: np.ndarray) -> _Part:
        """The rows ``keep`` (a mask or indices)."""
        return _Part(self.rows[keep], RunInputs(*(a[keep] for a in self.runs)),
                     Profiles(*(a[keep] for a in self.prof)),
                     SegmentStarts(*(a[keep] for a in self.segs)), self.seed[keep],
                     self.std[keep])


def _alone(row: int, cfg: RunConfig) -> _Part:
    runs, prof, segs, _ = pack_runs([cfg])
    sc = cfg.scenario
    return _Part(np.array([row]), runs, prof, segs, np.array([sc.seed], dtype=np.int64),
                 np.array([[sc.omega_noise_std_rad_s, sc.pressure_noise_std_pa]]))


def _fields(obj: Any) -> dict[str, Any]:
    return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}


def _on_grid(t: Any, ts: np.ndarray) -> np.ndarray:
    """`RunConfig`'s test of a time on the sample grid, elementwise."""
    k = t / ts
    return np.abs(k - np.rint(k)) <= 1e-6 * np.maximum(1.0, k)


def _grid_refused(sc: Scenario, duration: np.ndarray, ts: np.ndarray,
                  substeps: np.ndarray) -> np.ndarray:
    """`RunConfig`'s and `Scenario`'s checks of the sample grid and the duration, per row."""
    steps = np.rint(duration / ts)
    bad = (steps > MAX_SAMPLES) | ~_on_grid(duration, ts) | (steps < 2)
    bad |= np.minimum(steps, MAX_SAMPLES + 1).astype(np.int64) * substeps > MAX_SUBSTEPS
    for name in ("reference_steps", "torque_steps"):
        times = [t for t, _ in getattr(sc, name)]
        for t in times:
            bad |= t > duration
        for t in times[1:]:
            bad |= ~_on_grid(t, ts) | (t >= duration)
    return bad


def _group(c: str, base: RunConfig, rows: np.ndarray, cols: dict[str, np.ndarray],
           slots: dict[str, int], set_keys: set[str]) -> tuple[_Part, np.ndarray]:
    """The rows of one group: ``base`` with the array keys ``cols`` written in; and which
    rows the checks on the columns refuse. ``set_keys`` are every key that sets the
    rows of ``c`` (the fixed ones and the varied ones)."""
    k = len(rows)
    bad = np.zeros(k, dtype=bool)

    def section(name: str, obj: Any) -> SimpleNamespace:
        ns = SimpleNamespace(**_fields(obj))
        for key, x in cols.items():
            s, _, field = key.partition(".")
            if s == name and key not in slots:
                setattr(ns, field, x)
        return ns

    for key, x in cols.items():
        if key == "scenario.seed":
            bad |= x < 0
        elif key in slots:
            bad |= ~np.isfinite(x) | (np.abs(x) > PROFILES[key][1])
        else:
            r = _range(key)
            assert r is not None
            bad |= ~r.holds(x)
    ctrl = base.controller
    plant = section("plant", base.params)
    assert set(vars(plant)) == set(PLANT_RANGES)
    gains = {f: section(f, v) for f, v in _fields(ctrl).items() if f != "model"}
    if "pid" in gains and any(k_.startswith("pid.") for k_ in cols):
        g = gains["pid"]
        bad |= np.broadcast_to(all_zero(g.kp, g.ki, g.kd), (k,))
    sc = section("scenario", base.scenario)
    sim = section("sim", base.settings)
    ts = np.broadcast_to(np.asarray(sim.sample_time_s, dtype=float), (k,))
    substeps = np.broadcast_to(substeps_of(sim.sample_time_s, sim.max_substep_s), (k,))
    timing = [key for key in cols if key.startswith("sim.") or key == "scenario.duration_s"]
    if timing:
        if "sim.max_substep_s" in set_keys:
            bad |= np.asarray(sim.max_substep_s) > sim.sample_time_s
        bad |= _grid_refused(base.scenario, np.asarray(sc.duration_s, dtype=float), ts, substeps)

    one, prof1, segs1, _ = pack_runs([base])
    rep = np.zeros(k, dtype=np.int64)
    runs = RunInputs(*(np.ascontiguousarray(a[rep]) for a in one))
    pl = coefficients_into(plant, np.empty((N_PC, k)))
    runs.plant[:] = pl.T
    model_keys = {key.partition(".")[2] for key in set_keys if key.startswith("model.")}
    if model_keys:
        # `apply_overrides` starts a model from the row's own plant (a controller's model is
        # None until a model.* key sets it), then sets the model keys: the fixed and text ones
        # as in the group's configuration, the array ones from their columns.
        model = SimpleNamespace(**vars(plant))
        for name in model_keys:
            setattr(model, name, cols.get(f"model.{name}", getattr(ctrl.model, name)))
        runs.model[:] = coefficients_into(model, np.empty((N_PC, k))).T
    else:
        runs.model[:] = pl.T
    cp = np.zeros((N_CPARAMS, k))
    CONTROLLERS[c].pack_into(SimpleNamespace(**gains), cp)
    runs.param[:] = cp.T
    runs.ts[:] = ts
    runs.substeps[:] = substeps
    runs.n[:] = np.rint(np.asarray(sc.duration_s) / ts).astype(np.int64) + 1
    prof = Profiles(*(np.ascontiguousarray(a[rep]) for a in prof1))
    for key, j in slots.items():
        getattr(prof, f"{PROFILES[key][0]}_v")[:, j] = cols[key]
    segs = SegmentStarts(*(np.ascontiguousarray(a[rep]) for a in segs1))
    starts = segment_starts(base.scenario)
    for j, (t, _) in enumerate(starts):
        segs.index[:, j] = np.rint(t / ts).astype(np.int64)
    seed = np.broadcast_to(np.asarray(sc.seed, dtype=np.int64), (k,)).copy()
    std = np.empty((k, 2))
    std[:, 0], std[:, 1] = sc.omega_noise_std_rad_s, sc.pressure_noise_std_pa
    return _Part(rows, runs, prof, segs, seed, std), bad


def pack_block(spec: SweepSpec, values: dict[str, np.ndarray], n: int) -> PackedBlock:
    """Check and pack the rows of ``n`` samples (``values``: each varied key's drawn values
    for these samples, `sampling.draw` sliced); see the module docstring."""
    reps = len(spec.controllers)
    parts: list[_Part] = []
    invalid: dict[int, str] = {}

    def alone(row: int, c: str, i: int) -> None:
        texts = {v.key: v.text(values[v.key][i]) for v in spec.vary}
        try:
            parts.append(_alone(row, spec.config(c, texts)))
        except EhvsError as exc:
            invalid[row] = str(exc)

    for ci, c in enumerate(spec.controllers):
        keys = [v for v in spec.vary if spec.applies(v.key, c)]
        arrays = [v for v in keys if array_key(v, values[v.key])]
        others = [v for v in keys if v not in arrays]
        slots = {v.key: j for v in arrays if (j := _profile_slot(v)) is not None}
        set_keys = {key for key, _ in spec.fixed if spec.applies(key, c)} | {v.key for v in keys}
        groups: dict[tuple[str, ...], list[int]] = {}
        for i in range(n) if others else ():
            groups.setdefault(tuple(v.text(values[v.key][i]) for v in others), []).append(i)
        if not others:
            groups[()] = list(range(n))
        for texts, members in groups.items():
            idx = np.array(members, dtype=np.int64)
            rows = idx * reps + ci
            fixed = dict(zip((v.key for v in others), texts, strict=True))
            fixed.update({v.key: v.format.format("0.0") for v in arrays if v.key in slots})
            try:
                base = spec.config(c, fixed)
            except EhvsError:
                for i, row in zip(idx, rows, strict=True):
                    alone(int(row), c, int(i))
                continue
            part, bad = _group(c, base, rows, {v.key: values[v.key][idx] for v in arrays},
                               slots, set_keys)
            if bad.any():
                part = part.take(~bad)
                for i, row in zip(idx[bad], rows[bad], strict=True):
                    alone(int(row), c, int(i))
            parts.append(part)
    return _assemble(parts, invalid)


def _pad(arrays: list[np.ndarray], width: int) -> np.ndarray:
    """The 2-D ``arrays`` stacked, each padded with zeros to ``width`` columns."""
    out = np.zeros((sum(len(a) for a in arrays), width), dtype=arrays[0].dtype)
    i = 0
    for a in arrays:
        out[i:i + len(a), : a.shape[1]] = a
        i += len(a)
    return out


def _assemble(parts: list[_Part], invalid: dict[int, str]) -> PackedBlock:
    """The parts as one set of inputs in block-row order, padded as `pack_runs` pads."""
    parts = [p for p in parts if len(p.rows)]
    if not parts:
        return PackedBlock(np.zeros(0, dtype=np.int64), pack_runs([]), invalid)
    rows = np.concatenate([p.rows for p in parts])
    order = np.argsort(rows, kind="stable")
    runs = RunInputs(*(np.concatenate(a)[order] for a in zip(*(p.runs for p in parts),
                                                             strict=True)))
    pw = max(p.prof.ref_t.shape[1] for p in parts), max(p.prof.tq_t.shape[1] for p in parts)
    prof = []
    for j, name in enumerate(Profiles._fields):
        arrays = [p.prof[j] for p in parts]
        width = pw[0] if name.startswith("ref") else pw[1]
        prof.append((np.concatenate(arrays) if name.endswith("_len")
                     else _pad(arrays, width))[order])
    sw = max(p.segs.index.shape[1] for p in parts)
    segs = SegmentStarts(_pad([p.segs.index for p in parts], sw)[order],
                         _pad([p.segs.is_ref for p in parts], sw)[order],
                         np.concatenate([p.segs.count for p in parts])[order])
    seed = np.concatenate([p.seed for p in parts])[order]
    std = np.concatenate([p.std for p in parts])[order]
    noisy = np.flatnonzero((std[:, 0] > 0.0) | (std[:, 1] > 0.0))
    row = np.full(len(rows), -1, dtype=np.int64)
    width = int(runs.n[noisy].max()) if len(noisy) else 1
    nw, npr = np.zeros((max(1, len(noisy)), width)), np.zeros((max(1, len(noisy)), width))
    for j, i in enumerate(noisy):
        row[i] = j
        a, b = noise_of(int(seed[i]), std[i, 0], std[i, 1], int(runs.n[i]))
        nw[j, : len(a)] = a
        npr[j, : len(b)] = b
    return PackedBlock(rows[order], (runs, Profiles(*prof), segs, Noise(row, nw, npr)), invalid)

