"""Issue 20's targets, side by side: the figures of one ``nox -s benchmark`` and the record
of ``nox -s benchmark-million``, rendered into reports/benchmark.md.

Standard library only: the noxfile (whose Python has no ehvs) loads it from its file.
``figures`` reads the outputs of one benchmark run (bench_engine's JSON, the texts of
bench_sweep and bench_filters); ``targets_table`` sets each target beside its figure as a
share of its budget (<= 1 meets it); ``million_section`` renders the million-run record
(`bench_million.py --json`); ``splice`` replaces one ``## `` section of the file.
"""

from __future__ import annotations

import re

MILLION = "Million-run record"
TARGETS = "Targets"


def figures(engine: dict | None, sweeps: str, filters: str) -> dict:
    """The figures the targets need, from one benchmark run (missing ones left out)."""
    fig: dict = {}
    if engine:
        fig.update({k: engine[k] for k in ("engine_ns", "old_ns", "floor_ns", "lockstep_ns",
                                           "engine_vs_lockstep", "speedup_vs_old",
                                           "simulate_ms", "simulate_best_ms") if k in engine})
    for key, pattern in (("local_s", r"ehvs sweep, local pool, \d+ proc\s+([\d.]+)\s"),
                         ("dask_s", r"ehvs sweep, dask, \d+ workers\s+([\d.]+)\s")):
        m = re.search(pattern, sweeps)
        if m:
            fig[key] = float(m[1])
    m = re.search(r"in fresh processes, (\d+) rounds[^\n]*?median (\d+)%", sweeps)
    if m:
        fig["dask_paired_rounds"], fig["dask_paired_pct"] = int(m[1]), int(m[2])
    m = re.search(r"sweep time \(the runs[^\n]*?\): local pool ([\d.]+) s, dask ([\d.]+) s", sweeps)
    if m:
        fig["local_sweep_s"], fig["dask_sweep_s"] = float(m[1]), float(m[2])
    m = re.search(r"in blocks of (\d+) samples", sweeps)
    if m:
        fig["block_samples"] = int(m[1])
    m = re.search(r"at a spec's default block size \((\d+) samples[^\n]*?dask runs/s = (\d+)%", sweeps)
    if m:
        fig["default_block_samples"], fig["dask_default_block_pct"] = int(m[1]), int(m[2])
    m = re.search(r"the engine alone \(.*?10,000 runs = [\d.]+ CPU s = ([\d.]+) s on", sweeps)
    if m:
        fig["compute_floor_s"] = float(m[1])
    for m in re.finditer(r"^(kf|ekf|ukf)\s+at[^\n]*?compiled\s+([\d.]+) \(\s*([\d.]+)\) ms",
                         filters, re.M):
        fig[f"{m[1]}_ms"] = float(m[3])
    return fig


def _row(target: str, measured: str, share: float | None) -> str:
    if share is None:
        return f"| {target} | {measured} | - | not measured |"
    return f"| {target} | {measured} | {share:.2f} | {'yes' if share <= 1.0 else 'no'} |"


def targets_table(fig: dict, million: dict | None) -> str:
    """One row per target: what was measured, its share of the budget, met or not."""
    rows = ["| target | measured | share of budget | met |", "|---|---|---|---|"]
    if "engine_vs_lockstep" in fig:
        rows.append(_row(
            "engine per run <= 1.5x the scalar floor / lane speed-up (the lockstep floor)",
            f"{fig['engine_ns']:.0f} ns per plant-sample, {fig['engine_vs_lockstep']:.2f}x the "
            f"lockstep floor's {fig['lockstep_ns']:.0f} (scalar floor {fig['floor_ns']:.0f})",
            fig["engine_vs_lockstep"] / 1.5))
        rows.append(_row("engine per run >= 5x today's run_block",
                         f"{fig['speedup_vs_old']:.1f}x ({fig['old_ns']:.0f} ns)",
                         5.0 / fig["speedup_vs_old"]))
    else:
        rows.append(_row("engine per run vs the floors and today's run_block", "-", None))
    if "local_sweep_s" in fig:  # the runs' own time (the summary line's X), the CLI's wall beside it
        floor = (f"; the engine alone {fig['compute_floor_s']:.2f} s on the cores"
                 if "compute_floor_s" in fig else "")
        blocks = (f", blocks of {fig['block_samples']} samples" if "block_samples" in fig else "")
        rows.append(_row("10,000 two-second runs <= 4 s of sweep time on 2 cores (local pool)",
                         f"{fig['local_sweep_s']:.2f} s of sweep time ({fig['local_s']:.2f} s the "
                         f"whole command{floor}{blocks})", fig["local_sweep_s"] / 4.0))
    elif "local_s" in fig:
        rows.append(_row("10,000 two-second runs <= 4 s on 2 cores (local pool, the whole command)",
                         f"{fig['local_s']:.2f} s", fig["local_s"] / 4.0))
    else:
        rows.append(_row("10,000 two-second runs <= 4 s (local pool)", "-", None))
    if "dask_paired_pct" in fig:
        share = fig["dask_paired_pct"] / 100.0
        beside = (f"; the single pair beside the others {fig['local_sweep_s'] / fig['dask_sweep_s']:.0%}"
                  if "local_sweep_s" in fig and "dask_sweep_s" in fig else "")
        blocks = (f" in blocks of {fig['block_samples']} samples" if "block_samples" in fig else "")
        if "dask_default_block_pct" in fig:
            beside += (f"; at the default {fig['default_block_samples']} samples a block (one pair) "
                       f"{fig['dask_default_block_pct']}%")
        rows.append(_row("Dask >= 90 % of the local pool (runs/s)",
                         f"{fig['dask_paired_pct']}% by sweep time{blocks}, the median of "
                         f"{fig['dask_paired_rounds']} rounds in fresh processes, the order "
                         f"alternating{beside}", 0.9 / share))
    elif "local_sweep_s" in fig and "dask_sweep_s" in fig:
        share = fig["local_sweep_s"] / fig["dask_sweep_s"]
        rows.append(_row("Dask >= 90 % of the local pool (runs/s)",
                         f"{share:.0%} by sweep time ({fig['dask_sweep_s']:.2f} s), "
                         f"{fig['local_s'] / fig['dask_s']:.0%} by the whole command's wall",
                         0.9 / share))
    elif "local_s" in fig and "dask_s" in fig:
        rows.append(_row("Dask >= 90 % of the local pool (runs/s, the whole command)",
                         f"{fig['local_s'] / fig['dask_s']:.0%} ({fig['dask_s']:.2f} s)",
                         0.9 / (fig["local_s"] / fig["dask_s"])))
    else:
        rows.append(_row("Dask >= 90 % of the local pool", "-", None))
    if "simulate_ms" in fig:
        rows.append(_row("`simulate` of a 2 s paper run <= 2 ms",
                         f"{fig['simulate_ms']:.2f} ms median ({fig['simulate_best_ms']:.2f} best)",
                         fig["simulate_ms"] / 2.0))
    else:
        rows.append(_row("`simulate` of a 2 s paper run <= 2 ms", "-", None))
    for f in ("kf", "ekf", "ukf"):
        key = f"{f}_ms"
        rows.append(_row(f"{f.upper()} <= 50 ms for a 2 s run",
                         f"{fig[key]:.1f} ms median" if key in fig else "-",
                         fig[key] / 50.0 if key in fig else None))
    if million:
        how = ("measured" if million["measured_runs"] == 1_000_000 else
               f"from {million['measured_runs']:,} runs")
        rows.append(_row("a million runs <= 10 minutes on 2 cores (dask)",
                         f"{million['million_wall_s']:.0f} s ({how}, commit {million['commit']})",
                         million["million_wall_s"] / million["target_s"]))
    else:
        rows.append(_row("a million runs <= 10 minutes on 2 cores (dask)",
                         "not yet recorded: `nox -s benchmark-million`", None))
    if "load" in fig:
        before, after = fig["load"]
        rows.append(f"\nOne run of `nox -s benchmark`, load average {before:.2f} before and "
                    f"{after:.2f} after on this machine's cores (other processes share them: "
                    "times grow with the load, ratios of ways timed side by side less).")
    steal = {k: v for k, v in fig.get("steal", {}).items() if v is not None}
    if steal:
        rows.append("CPU time the hypervisor gave to other guests meanwhile (steal, /proc/stat), "
                    "a share of this machine's CPU time: "
                    + ", ".join(f"{k} {v:.1f} %" for k, v in steal.items())
                    + " (each part's times are longer by about that much).")
    return "\n".join(rows)


def cpu_ticks() -> tuple[int, int] | None:
    """(steal, all) clock ticks of every CPU so far, from the first line of /proc/stat; None
    where there is none. Steal is time the hypervisor gave this machine's virtual CPUs to
    other guests while they had work: a timing taken under it is longer by about that much."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
    except OSError:
        return None
    if len(fields) < 9 or fields[0] != "cpu":
        return None
    ticks = [int(x) for x in fields[1:9]]  # user nice system idle iowait irq softirq steal
    return ticks[7], sum(ticks)


def steal_pct(before: tuple[int, int] | None, after: tuple[int, int] | None) -> float | None:
    """The share (%) of the CPU time between two `cpu_ticks` readings that was stolen."""
    if before is None or after is None or after[1] <= before[1]:
        return None
    return 100.0 * (after[0] - before[0]) / (after[1] - before[1])


def record_text(r: dict) -> str:
    """The million-run record (`bench_million.py`'s JSON) as text."""
    one, two = r["one_worker"], r["two_workers"]
    lines = [
        f"recorded on commit {r['commit']}, {r['date']}; {r['cores']} cores, load average "
        f"{r['load_before']:.2f} before, {r['load_after']:.2f} after",
        f"spec: torque-step, 2 s at 10 kHz, pid + adaptive-dsc, blocks of {r['block_runs']} "
        "runs; a local dask cluster (scheduler + single-thread workers on 127.0.0.1, no "
        "nanny); the client is `ehvs sweep --scheduler`, its workers write their blocks",
        f"{'point':<24}{'runs':>10}{'wall s':>9}{'runs s':>9}{'runs/s':>9}{'client MB':>11}"
        f"{'workers MB':>16}",
    ]
    for name, p in (("1 worker (shorter run)", one), ("2 workers", two)):
        lines.append(f"{name:<24}{p['runs']:>10}{p['wall_s']:>9.1f}{p['runs_time_s']:>9.1f}"
                     f"{p['runs_per_s']:>9.0f}{p['client_peak_mb']:>11.0f}"
                     f"{' / '.join(f'{x:.0f}' for x in p['worker_peaks_mb']):>16}")
    lines.append(f"scaling 1 -> 2 workers: {r['scaling']:.2f}x runs/s ({r['scaling'] / 2:.0%} "
                 f"of linear; runs/s from each summary's runs time; the 1-worker sweep is "
                 f"{one['runs']} runs)")
    how = ("measured" if two["runs"] == 1_000_000 else
           f"extrapolated from {two['runs']} runs")
    verdict = "within" if r["million_wall_s"] <= r["target_s"] else "OVER"
    lines.append(f"a million runs: {r['million_wall_s']:.0f} s wall ({how}), {verdict} the "
                 f"{r['target_s']:.0f} s target")
    return "\n".join(lines)


def million_section(record: dict | None) -> str:
    """The body of the million-run section."""
    if record is None:
        return ("Not yet recorded on this commit: `nox -s benchmark-million` (about 12 "
                "minutes of both cores; `-- --runs N` for a shorter one) writes it here.\n")
    return "```\n" + record_text(record) + "\n```\n"


def splice(text: str, heading: str, body: str, *, after: str | None = None) -> str:
    """``text`` with the section ``## heading`` replaced by ``body`` (appended if absent,
    or inserted before the section ``## after`` if given and present)."""
    block = f"## {heading}\n\n{body.rstrip()}\n\n"
    m = re.search(rf"^## {re.escape(heading)}\n.*?(?=^## |\Z)", text, re.M | re.S)
    if m:
        return text[: m.start()] + block + text[m.end():]
    if after is not None:
        n = re.search(rf"^## {re.escape(after)}\n", text, re.M)
        if n:
            return text[: n.start()] + block + text[n.start():]
    return text.rstrip() + "\n\n" + block
