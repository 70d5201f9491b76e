"""``--set SECTION.FIELD=VALUE`` overrides of a run configuration.

Sections: ``scenario``, ``plant``, ``sim`` (`SimSettings`), ``dsc``, ``adaptive``,
``pid``, ``kalman`` (the controller's gain sections) and ``model`` (the plant the
controller is designed on; default: the true plant). Field names are the
dataclasses' own, so the CLI and the API speak the same names.
"""

from __future__ import annotations

import dataclasses
import types
from typing import Any, Union, get_args, get_origin

from .controllers import SECTION_TYPES
from .errors import ParameterError
from .fields import field_types
from .model.params import PlantParams
from .model.scenarios import Scenario
from .run import RunConfig, SimSettings

__all__ = ["RUN_SECTIONS", "SECTIONS", "apply_overrides", "check_distinct", "parse_override"]

RUN_SECTIONS: dict[str, type] = {"scenario": Scenario, "plant": PlantParams, "sim": SimSettings}
"""The sections every run has, whatever its controller."""

SECTIONS: dict[str, type] = {**RUN_SECTIONS, **SECTION_TYPES}
"""Every ``--set`` section and the dataclass its fields belong to (the controllers' gains
sections are `ehvs_analysis.controllers.SECTION_TYPES`)."""


def parse_override(text: str) -> tuple[str, str, str]:
    """Split ``"section.field=value"``; raise `ParameterError` on a malformed item."""
    key, sep, value = str(text).partition("=")
    section, dot, name = key.strip().partition(".")
    if not sep or not dot or not name:
        raise ParameterError(
            f"--set {text!r} is not SECTION.FIELD=VALUE; allowed sections: {', '.join(SECTIONS)}"
        )
    if section not in SECTIONS:
        raise ParameterError(f"--set {text!r}: unknown section {section!r}; allowed: {', '.join(SECTIONS)}")
    fields = [f.name for f in dataclasses.fields(SECTIONS[section])]
    if name not in fields:
        raise ParameterError(
            f"--set {text!r}: {section} has no field {name!r}; allowed: {', '.join(fields)}"
        )
    return section, name, value.strip()


def check_distinct(items: list[str]) -> None:
    """Raise `ParameterError` if two items set the same ``SECTION.FIELD``.

    `apply_overrides` lets the last one win (a sweep may layer values on a base); on
    the command line a key given twice is a mistake, so the CLI refuses it.
    """
    seen: dict[tuple[str, str], str] = {}
    for item in items:
        section, name, value = parse_override(item)
        if (section, name) in seen:
            raise ParameterError(f"--set {section}.{name} is given twice ({seen[section, name]!r} "
                                 f"and {value!r}); give it once")
        seen[section, name] = value


def _convert(section: str, cls: type, name: str, value: str) -> Any:
    hint = field_types(cls)[name]
    args = set(get_args(hint)) if get_origin(hint) in (Union, types.UnionType) else {hint}
    if type(None) in args and value.lower() in ("none", "null", ""):
        return None
    if str in args:
        return value
    if int in args and float not in args:
        try:
            return int(value)
        except ValueError:
            raise ParameterError(f"{section}.{name} = {value!r} is not an integer; allowed: "
                                 "an integer, e.g. 3") from None
    if float in args:
        try:
            return float(value)
        except ValueError:
            raise ParameterError(f"{section}.{name} = {value!r} is not a number; allowed: "
                                 "a number, e.g. 2.5e-3") from None
    return value  # tuples (step profiles, initial state) are parsed by the dataclass


def apply_overrides(
    config: RunConfig, items: list[str], *, skip_missing_sections: bool = False
) -> RunConfig:
    """Return ``config`` with each ``SECTION.FIELD=VALUE`` applied, validated.

    A gains section the controller does not have (``dsc.*`` for a PID) is an error,
    unless ``skip_missing_sections`` (used when one command runs several
    controllers, so ``--set dsc.k1_rad_s2=...`` reaches the ones that have it).
    """
    changes: dict[str, dict[str, Any]] = {}
    for item in items:
        section, name, value = parse_override(item)
        changes.setdefault(section, {})[name] = _convert(section, SECTIONS[section], name, value)
    sc, params, st, ctrl = config.scenario, config.params, config.settings, config.controller
    if "scenario" in changes:
        sc = dataclasses.replace(sc, **changes.pop("scenario"))
    if "plant" in changes:
        params = dataclasses.replace(params, **changes.pop("plant"))
    if "sim" in changes:
        sim = changes.pop("sim")
        st = dataclasses.replace(st, **sim)
        if "max_substep_s" in sim and st.max_substep_s > st.sample_time_s:
            raise ParameterError(
                f"sim.max_substep_s = {st.max_substep_s:g} s is longer than sim.sample_time_s = "
                f"{st.sample_time_s:g} s (the plant steps once per sample at most); allowed: at "
                "most the sample time")
    ctrl_fields = {f.name for f in dataclasses.fields(ctrl)}
    for section, values in changes.items():
        if section not in ctrl_fields:
            if skip_missing_sections:
                continue
            raise ParameterError(
                f"--set {section}.*: controller {ctrl.name!r} has no {section!r} section; "
                f"allowed: {', '.join(sorted(ctrl_fields | {'scenario', 'plant', 'sim'}))}"
            )
        current = getattr(ctrl, section)
        if current is None:  # model=None means "the true plant": start from it
            current = params
        try:
            new = dataclasses.replace(current, **values)
        except ParameterError as exc:  # the model is a PlantParams, whose errors say plant.*
            if section != "model":
                raise
            raise ParameterError(str(exc).replace("plant.", "model.", 1)) from None
        ctrl = dataclasses.replace(ctrl, **{section: new})
    return RunConfig(scenario=sc, controller=ctrl, params=params, settings=st)
