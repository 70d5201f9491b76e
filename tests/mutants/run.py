"""Mutation testing by hand-written mutants: does the suite notice the slips developers make?

Each mutant of ``mutants.toml`` is one exact text replacement in one file. For each, a
fresh copy of the repository (the working tree, numba's cache included so only the
mutated module compiles again) gets the replacement, then pytest runs in the copy: the
mutant's own ``tests`` (its file's tests, fast); with ``--suite``, a mutant that
survives them is then run against the whole fast suite (``-m "not slow"``, minutes
each). A mutant is *killed* when a test fails, *survives* when none does, is *stale*
when its ``old`` text is no longer in its file exactly once, and *error* when its
tests cannot run (none collected, a usage error). The score (killed / mutants that
ran) and the survivors go to ``reports/mutants.md``.

Run by hand (``nox -s mutants``), not in CI: it runs the tests once per mutant.

    python tests/mutants/run.py [--out reports/mutants.md] [--only ID ...] [--suite]
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MUTANTS = Path(__file__).with_name("mutants.toml")
SKIP = {".git", ".nox", ".pytest_cache", ".hypothesis", ".ruff_cache", "runs"}
TIMEOUT_S = 1800


@dataclass
class Outcome:
    id: str
    file: str
    slip: str
    status: str  # "killed", "survived", "stale", "error" (the entry's tests did not run)
    stage: str  # "own tests", "fast suite", ""
    by: str  # the first failing test, or why
    seconds: float


def _copy(dst: Path) -> None:
    """The working tree (and __pycache__, where numba keeps its cache) into ``dst``; file
    times kept, so the copy's unmutated modules use the compiled code already there."""
    def ignore(folder: str, names: list[str]) -> set[str]:
        return {n for n in names if n in SKIP and Path(folder) == ROOT}

    shutil.copytree(ROOT, dst, ignore=ignore, symlinks=True, dirs_exist_ok=True)
    (dst / "runs").mkdir(exist_ok=True)
    for name in ("README.md",):  # the runs folder's own README is tested
        if (ROOT / "runs" / name).exists():
            shutil.copy2(ROOT / "runs" / name, dst / "runs" / name)


def _env(copy: Path) -> dict[str, str]:
    env = dict(os.environ, PYTHONPATH=str(copy), PYTHONDONTWRITEBYTECODE="1")
    env.pop("PYTEST_ADDOPTS", None)
    return env


def _pytest(copy: Path, args: list[str]) -> tuple[int, str]:
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "-p",
           "no:randomly", "-rfE", *args]
    try:
        done = subprocess.run(cmd, cwd=copy, env=_env(copy), capture_output=True, text=True,
                              timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        return -1, f"timeout after {TIMEOUT_S} s"
    failed = re.findall(r"^(?:FAILED|ERROR) (.+?)(?: - .*)?$", done.stdout, re.M)
    return done.returncode, failed[0] if failed else done.stdout.strip().splitlines()[-1:][0]


def _check_copy_imports_itself(copy: Path) -> None:
    out = subprocess.run([sys.executable, "-c", "import ehvs_analysis; print(ehvs_analysis.__file__)"],
                         cwd=copy, env=_env(copy), capture_output=True, text=True, check=True)
    where = Path(out.stdout.strip()).resolve()
    if copy.resolve() not in where.parents:
        raise SystemExit(f"the copy imports ehvs_analysis from {where}, not from itself")


def run_one(m: dict, base: Path, work: Path, suite: bool) -> Outcome:
    t0 = time.monotonic()
    copy = work / m["id"]
    shutil.copytree(base, copy, symlinks=True)
    try:
        path = copy / m["file"]
        text = path.read_text()
        if text.count(m["old"]) != 1:
            return Outcome(m["id"], m["file"], m["slip"], "stale", "",
                           f"`old` found {text.count(m['old'])} times", 0.0)
        path.write_text(text.replace(m["old"], m["new"]))
        stages = [("own tests", m["tests"])]
        if suite:
            stages.append(("fast suite", ["-m", "not slow"]))
        for stage, args in stages:
            rc, by = _pytest(copy, args)
            if rc in (3, 4, 5):  # internal error, usage error, no test collected: fix the entry
                return Outcome(m["id"], m["file"], m["slip"], "error", stage,
                               f"pytest exit {rc}: {by}", time.monotonic() - t0)
            if rc != 0:  # 1: a test failed; 2: collection failed (e.g. the module does not import)
                if rc not in (1, -1):
                    by = f"pytest exit {rc}: {by}"
                return Outcome(m["id"], m["file"], m["slip"], "killed", stage, by,
                               time.monotonic() - t0)
        return Outcome(m["id"], m["file"], m["slip"], "survived", "", "no test failed",
                       time.monotonic() - t0)
    finally:
        shutil.rmtree(copy, ignore_errors=True)


def report(outcomes: list[Outcome], suite: bool) -> str:
    applied = [o for o in outcomes if o.status in ("killed", "survived")]
    killed = [o for o in applied if o.status == "killed"]
    own = [o for o in killed if o.stage == "own tests"]
    survivors = [o for o in applied if o.status == "survived"]
    stale = [o for o in outcomes if o.status in ("stale", "error")]
    pct = 100.0 * len(killed) / len(applied) if applied else 0.0
    lines = [
        "# Mutants",
        "",
        "Hand-written mutants (`tests/mutants/mutants.toml`), each a plausible slip made in a",
        "copy of the repository, run by hand with `nox -s mutants` (not in CI). A mutant is",
        "killed when one of its own tests fails (the tests of its file, listed with it)"
        + (", or, for one that survives them, a test of the fast suite (`-m \"not slow\"`)."
           if suite else "; this run did not try survivors on the fast suite (`-- --suite`)."),
        "",
        f"**Score: {len(killed)} of {len(applied)} killed ({pct:.0f} %)**; "
        + (f"{len(own)} by their own tests, {len(killed) - len(own)} by the fast suite; "
           if suite else "")
        + f"{len(survivors)} survived" + (f"; {len(stale)} not run (stale: their code moved, or "
                                        "error: their tests did not run)." if stale else "."),
        "",
        "## Survivors",
        "",
    ]
    if survivors:
        lines += ["| mutant | file | slip |", "|---|---|---|"]
        lines += [f"| `{o.id}` | `{o.file}` | {o.slip} |" for o in survivors]
    else:
        lines.append("None.")
    lines += ["", "## Every mutant", "", "| mutant | file | slip | result | first failing test |",
              "|---|---|---|---|---|"]
    for o in outcomes:
        result = o.status + (f" ({o.stage})" if o.stage else "")
        lines.append(f"| `{o.id}` | `{o.file}` | {o.slip} | {result} | `{o.by}` |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(ROOT / "reports" / "mutants.md"))
    p.add_argument("--only", nargs="*", default=None, help="run these mutant ids only")
    p.add_argument("--suite", action="store_true",
                   help="run a mutant that survives its own tests against the fast suite too")
    args = p.parse_args(argv)
    mutants = tomllib.loads(MUTANTS.read_text())["mutant"]
    ids = [m["id"] for m in mutants]
    if len(set(ids)) != len(ids):
        raise SystemExit("mutants.toml: duplicate ids")
    if args.only:
        unknown = set(args.only) - set(ids)
        if unknown:
            raise SystemExit(f"unknown mutant ids: {', '.join(sorted(unknown))}")
        mutants = [m for m in mutants if m["id"] in args.only]
    outcomes = []
    with tempfile.TemporaryDirectory(prefix="ehvs-mutants-") as tmp:
        base = Path(tmp) / "base"
        _copy(base)
        _check_copy_imports_itself(base)
        for i, m in enumerate(mutants, 1):
            o = run_one(m, base, Path(tmp), suite=args.suite)
            print(f"[{i}/{len(mutants)}] {o.id}: {o.status} {o.stage} {o.by} ({o.seconds:.0f} s)",
                  flush=True)
            outcomes.append(o)
    if args.only is None:
        Path(args.out).write_text(report(outcomes, args.suite))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
