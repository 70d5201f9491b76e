"""What a replayed run is called and how it is coloured: no Rerun call here.

A run is named by what tells it apart (`RunIdentity`): its controller and, for a
sweep's row, its sample and the parameters that differ from the nominal
configuration (the sweep's spec without its varied values when the run lies in a
sweep folder, else the paper's scenario, plant and controller defaults).

Colours (`family_colors`): one hue family per controller, the report's colour
(`ehvs_analysis.palette`) for the first run of each controller (the nominal one
when it is replayed), lighter and darker shades of the same hue for the others, so
no run ever borrows another controller's colour.
"""

from __future__ import annotations

import colorsys
import dataclasses
import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..run import Run, RunConfig

__all__ = ["RunIdentity", "config_differences", "family_colors", "identify", "nominal_config",
           "runs_markdown", "sample_of"]

Color = tuple[int, int, int]

_SECTION_OF = {"params": "plant", "settings": "sim", "scenario": "scenario"}
_SAMPLE_FILE = re.compile(r"sample-(\d+)$")
_SAMPLE_KEYS = ("sweep.sample", "sample")


@dataclass(frozen=True)
class RunIdentity:
    """What tells a replayed run apart from the others.

    Attributes
    ----------
    scenario, controller : str
    sample : int or None
        The sweep row's sample number (None: not a sweep's run).
    varied : dict of str to str
        ``--set`` key -> value text of every parameter that differs from the nominal.
    """

    scenario: str
    controller: str
    sample: int | None = None
    varied: dict[str, str] = field(default_factory=dict)

    @property
    def is_nominal(self) -> bool:
        """A run of the nominal configuration (no sample, nothing varied)."""
        return self.sample is None and not self.varied

    def label(self, *, with_scenario: bool = False, max_params: int = 2) -> str:
        """Legend name: ``pid``, ``pid #12 J=0.0031 β_e=3e8`` (the first ``max_params``
        varied parameters by `symbol`, 3 digits; all of them in full in `describe`)."""
        head = f"{self.scenario}/{self.controller}" if with_scenario else self.controller
        if self.sample is not None:
            head += f" #{self.sample}"
        shown = list(self.varied.items())[:max_params]
        if shown:
            head += " " + " ".join(f"{symbol(k)}={_short(v)}" for k, v in shown)
        if len(self.varied) > max_params:
            head += f" +{len(self.varied) - max_params} more"
        return head

    def short_label(self, *, with_scenario: bool = False) -> str:
        """The controller and sample alone (``pid #12``): what a run's detail and estimate
        series are named by, after its colour (`label` names its main lines)."""
        head = f"{self.scenario}/{self.controller}" if with_scenario else self.controller
        return head if self.sample is None else f"{head} #{self.sample}"

    def path_parts(self) -> tuple[str, ...]:
        """Entity path parts: ``(scenario, controller)`` and ``sample-N`` for a sweep's row."""
        parts = (self.scenario, self.controller)
        return (*parts, f"sample-{self.sample}") if self.sample is not None else parts

    def describe(self) -> list[str]:
        """Markdown list lines naming the sample and every varied parameter."""
        lines = [f"- sweep sample: {self.sample}"] if self.sample is not None else []
        if self.varied:
            lines.append("- differs from the nominal run in: " + ", ".join(
                f"`{k}` = {v}" for k, v in self.varied.items()))
        elif self.sample is not None:
            lines.append("- differs from the nominal run in: nothing")
        return lines


SYMBOLS = {
    "plant.inertia_kg_m2": "J", "plant.displacement_m3_rad": "D_m",
    "plant.viscous_damping_nm_s_rad": "B", "plant.leakage_m5_n_s": "C_t",
    "plant.bulk_modulus_pa": "β_e", "plant.chamber_volume_m3": "V_0",
    "plant.discharge_coefficient": "C_d", "plant.valve_gain_m2_v": "K_sv",
    "plant.valve_time_constant_s": "τ_sv", "plant.supply_pressure_pa": "P_s",
    "plant.oil_density_kg_m3": "ρ", "plant.max_voltage_v": "u_max",
    "scenario.torque_steps": "T_L steps", "scenario.reference_steps": "ω_ref steps",
}
"""Short names of the plant's parameters (docs/model.md's symbols) in legends."""

_UNIT_SUFFIX = re.compile(r"_(pa|s|v|nm|m2|m3|m5|kg|rad|hz|n)(_[a-z0-9]+)*$")


def symbol(key: str) -> str:
    """A ``--set`` key's short legend name: `SYMBOLS`, else the field without its unit."""
    return SYMBOLS.get(key) or _UNIT_SUFFIX.sub("", key.partition(".")[2]) or key


def _short(text: str) -> str:
    """A number's text in 3 significant digits without exponent padding (``4.5e8``)."""
    try:
        value = float(text)
    except ValueError:
        return text
    out = f"{value:.3g}"
    return re.sub(r"e([+-])0*(\d)", lambda m: "e" + ("-" if m.group(1) == "-" else "") + m.group(2),
                  out)


def sample_of(run: Run, path: Path | None = None) -> int | None:
    """A sweep row's sample number: from the run's metadata, else its file name
    (``sample-NNNNNNN.mcap``, what ``ehvs sweep --worst`` writes)."""
    for key in _SAMPLE_KEYS:
        text = str(run.metadata.get(key, "")).strip()
        if text.isdigit():
            return int(text)
    if path is not None:
        m = _SAMPLE_FILE.search(Path(path).name.removesuffix(".mcap"))
        if m:
            return int(m.group(1))
    return None


def _sweep_spec(path: Path) -> Any | None:
    """The spec of the sweep folder a worst run lies in (``DIR/worst/CONTROLLER/x.mcap``)."""
    from ..errors import EhvsError
    from ..sweep.spec import parse_spec

    for folder in list(Path(path).resolve().parents)[:3]:
        manifest = folder / "sweep.json"
        if manifest.is_file():
            try:
                return parse_spec(json.loads(manifest.read_text())["spec"], str(manifest))
            except (OSError, ValueError, KeyError, TypeError, EhvsError):
                return None
    return None


def nominal_config(run: Run, path: Path | None = None) -> RunConfig:
    """The configuration a run is compared with: its sweep's spec without the varied values
    (when ``path`` lies in a sweep folder of that controller), else the defaults of its
    scenario (by name) and controller."""
    from ..controllers import CONTROLLERS
    from ..model.scenarios import SCENARIOS

    name = run.controller.name
    spec = _sweep_spec(path) if path is not None else None
    if spec is not None and name in spec.controllers:
        return spec.config(name)
    scenario = SCENARIOS.get(run.scenario.name, run.scenario)
    controller = CONTROLLERS[name]() if name in CONTROLLERS else run.controller
    return RunConfig(scenario=scenario, controller=controller)


def _text(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list | tuple) and all(isinstance(v, list | tuple) and len(v) == 2
                                              for v in value):
        return ",".join(f"{t:g}:{v:g}" for t, v in value)
    return str(value)


def _flat(config: RunConfig) -> dict[str, Any]:
    d = config.to_dict()
    out: dict[str, Any] = {}
    for part, section in _SECTION_OF.items():
        for k, v in d[part].items():
            if k != "name":
                out[f"{section}.{k}"] = v
    for section, values in d["controller"].items():
        if isinstance(values, Mapping):
            for k, v in values.items():
                out[f"{section}.{k}"] = v
        elif section != "name":
            out[f"{section}"] = values
    return out


def config_differences(config: RunConfig, nominal: RunConfig) -> dict[str, str]:
    """``--set`` key -> value text (4 significant digits) of each field where ``config``
    differs from ``nominal``, in field order."""
    a, b = _flat(config), _flat(nominal)
    return {k: _text(v) for k, v in a.items() if b.get(k, object()) != v}


def identify(run: Run, path: Path | None = None) -> RunIdentity:
    """The `RunIdentity` of a run read from ``path``: a sweep's row (`sample_of`) with the
    parameters where it differs from `nominal_config`; any other run by its controller."""
    sample = sample_of(run, path)
    if sample is None:  # not a sweep's row: its controller names it
        return RunIdentity(scenario=run.scenario.name, controller=run.controller.name)
    nominal = nominal_config(run, path)
    if nominal.scenario.name != run.scenario.name:
        nominal = dataclasses.replace(nominal, scenario=run.scenario)
    return RunIdentity(scenario=run.scenario.name, controller=run.controller.name, sample=sample,
                       varied=config_differences(run.config, nominal))


_SHADE_STEPS = (0.15, -0.15, 0.3, -0.3, 0.075, -0.075, 0.225, -0.225, 0.375, -0.375)
_LIGHTNESS = (0.25, 0.85)


def family_colors(base: Color, n: int) -> list[Color]:
    """``n`` colours of one hue family: ``base`` first, then the same hue and saturation at
    other HLS lightness levels (steps of +-0.15 first, then finer ones, within 0.25-0.85),
    repeating in that order when ``n`` exceeds the levels (the line width then tells
    those runs apart)."""
    h, lightness, s = colorsys.rgb_to_hls(*(c / 255.0 for c in base))
    levels = [lightness] + [lightness + d for d in _SHADE_STEPS
                            if _LIGHTNESS[0] <= lightness + d <= _LIGHTNESS[1]]
    shades = [base] + [tuple(round(255 * x) for x in colorsys.hls_to_rgb(h, v, s))
                       for v in levels[1:]]
    return [shades[k % len(shades)] for k in range(n)]  # type: ignore[misc]


def runs_markdown(runs: Sequence[tuple[str, Color, RunIdentity | None]]) -> str:
    """The "Runs" panel: one row per run with its legend name, colour, sweep sample and
    every parameter that differs from the nominal run."""
    lines = ["## Runs", "", "| run | colour | sample | differs from the nominal in |",
             "|:---|:---|---:|:---|"]
    for label, color, ident in runs:
        sample = "" if ident is None or ident.sample is None else str(ident.sample)
        varied = "" if ident is None else ", ".join(f"`{k}` = {v}" for k, v in ident.varied.items())
        hex_color = "#{:02x}{:02x}{:02x}".format(*color)
        lines.append(f"| {label} | {hex_color} | {sample} | {varied or 'nothing (nominal)'} |")
    return "\n".join(lines) + "\n"
