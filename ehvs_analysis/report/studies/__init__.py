"""The report's studies: one module per study, one protocol, and `STUDIES`, the report's
table of contents.

The protocol (`base.Study`): each module exports one ``STUDY`` with

* ``name``: the stem of its ``reports/data/NAME.json`` (and of nothing else there);
* ``title``: its heading in ``reports/README.md``;
* ``product``: the frozen dataclass that file holds. Its JSON form is generic
  (`ehvs_analysis.report.products`: fields in order, tuples as lists, NaN as null, one
  rounding rule, a field's ``omit_none`` or ``resolution`` metadata, a ``JSON_ROOT`` for a
  file that is a mapping) and is read back with `products.read`: no per-type ``to_dict``;
* ``runs()``: the run entries the simulate stage writes under ``runs/`` for it (`StudyRun`:
  a path and a complete `RunConfig`; anything with ``relpath``, ``write(runs_dir)`` and
  ``load(runs_dir)``, such as the sweep's folder);
* ``compute(runs, done)``: its product, from its runs read back from the files (`Runs`,
  by path, loaded on first use) and ``done``, the products of the studies it names in
  ``after``, by name, as read back from their written files (the numbers the tables show);
  every window, threshold and case it uses is defined once, on its product (a field, or a
  ``ClassVar`` when the JSON does not carry it), and the prose reads it from there;
* ``section(product, page)``: its markdown (None: no section), drawing figures with
  ``page.figure(fig, "NAME.png")``, which returns the path to write in the markdown;
  ``page.runs(entries)`` reads runs back, ``page.products`` holds every product;
* optional ``inputs`` (data files another command writes, e.g. ``nox -s tune``) and
  ``files`` (text files written beside its JSON).

The analyze stage computes the studies in `STUDIES` order, a study after those it names in
``after``; the write stage puts the sections in `STUDIES` order into the page frame
(`ehvs_analysis.report.writer`: title, the claims, the model and gains, every other
section, reproducibility). Nothing else lists studies: a new study is one new module here,
imported below, and its line in `STUDIES` where its section goes (README, "How to add a
study"). The last study, provenance, is made from those before it (`provenance.of`): it
records every run they ask for.

For a study that grows (a failure-mode section of the sweep, fronts and convergence of the
tuning study): add the fields to its product (the JSON grows by them, nothing else changes),
compute them in its ``compute`` and write them in its ``section``; a new figure is one more
``page.figure``. A study that reads another's product names that study in ``after``.
"""

from __future__ import annotations

from . import (
    adaptation,
    chattering,
    claims,
    estimation,
    gamma_sweep,
    kf_dsc,
    lyapunov,
    margins,
    metrics,
    noise_study,
    provenance,
    robustness,
    sample_rate,
    sweep,
    sweep_failures,
    torque_learning,
    tuning_study,
)
from .base import Page, Runs, Study, StudyRun

__all__ = ["STUDIES", "Page", "Runs", "Study", "StudyRun"]

STUDIES: tuple[Study, ...] = (
    claims.STUDY,
    metrics.STUDY,
    margins.STUDY,
    estimation.STUDY,
    noise_study.STUDY,
    kf_dsc.STUDY,
    chattering.STUDY,
    lyapunov.STUDY,
    torque_learning.STUDY,
    adaptation.STUDY,
    gamma_sweep.STUDY,
    robustness.STUDY,
    sample_rate.STUDY,
    sweep.STUDY,
    sweep_failures.STUDY,
    tuning_study.STUDY,
)
STUDIES += (provenance.of(STUDIES),)  # last: the record of every run of those above
"""Every study of the report, in the order of its sections."""
