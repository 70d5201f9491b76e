"""benchmarks/targets.py: the host's steal, the noise the benchmark's tables carry."""

import importlib.util
import time
from pathlib import Path

_SPEC = importlib.util.spec_from_file_location(
    "_ehvs_targets", Path(__file__).resolve().parents[1] / "benchmarks" / "targets.py")
targets = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(targets)


def test_steal_is_a_share_of_the_cpu_time_between_two_readings():
    assert targets.steal_pct((10, 1000), (60, 2000)) == 5.0
    assert targets.steal_pct((10, 1000), (10, 1000)) is None  # no time between them
    assert targets.steal_pct(None, (60, 2000)) is None


def test_cpu_ticks_reads_proc_stat_and_counts_on():
    a = targets.cpu_ticks()
    if a is None:  # no /proc/stat (not Linux): the tables say nothing of steal
        return
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.1:  # 10 ticks of one CPU at the usual 100 Hz
        pass
    b = targets.cpu_ticks()
    assert b[1] > a[1] and 0 <= b[0] - a[0] <= b[1] - a[1]
    assert 0.0 <= targets.steal_pct(a, b) <= 100.0


def test_the_targets_table_says_each_parts_steal():
    fig = {"load": [0.5, 0.7], "steal": {"engine": 12.5, "sweeps": None}}
    text = targets.targets_table(fig, None)
    assert "steal, /proc/stat" in text and "engine 12.5 %" in text
    assert "sweeps" not in text.split("steal, /proc/stat")[1]  # a part not measured: left out


def test_the_dask_target_is_the_median_of_the_paired_rounds():
    sweeps = ("ehvs sweep, local pool, 2 proc             6.00     1667    0.600  15.00       1.000\n"
              "ehvs sweep, dask, 2 workers                8.00     1250    0.800  11.00       1.500\n"
              "sweep time (the runs, `N runs in X s`): local pool 5.00 s, dask 7.00 s; ...\n"
              "dask against the local pool in fresh processes, 3 rounds, the order alternating: "
              "sweep times local 5.00/5.10/4.90 s, dask 5.60/5.50/5.80 s; dask runs/s = "
              "89%/93%/84% of the local pool's, median 89%\n")
    fig = targets.figures({}, sweeps, "")
    assert fig["dask_paired_pct"] == 89 and fig["dask_paired_rounds"] == 3
    row = next(r for r in targets.targets_table(fig, None).splitlines() if "Dask" in r)
    assert "89% by sweep time, the median of 3 rounds" in row and "single pair beside the others 71%" in row
    assert "| no |" in row  # 89 % < 90 %


def test_the_sweep_rows_say_their_block_sizes():
    sweeps = ("sweep: torque-step, 5000 plants x 2 controllers = 10000 runs of 2 s at 10 kHz in "
              "blocks of 256 samples (512 runs); 2 cores; ...\n"
              "ehvs sweep, local pool, 2 proc             3.60     2777    0.360  12.93       0.685\n"
              "sweep time (the runs, `N runs in X s`): local pool 3.39 s, dask 3.77 s; ...\n"
              "dask against the local pool in fresh processes, 3 rounds, the order alternating: "
              "sweep times local 3.33/3.30/3.34 s, dask 3.72/3.71/3.88 s; dask runs/s = "
              "89%/89%/86% of the local pool's, median 89%\n"
              "the same at a spec's default block size (64 samples, 128 runs a block, one pair): "
              "local 4.08 s, dask 4.94 s, dask runs/s = 83% of the local pool's\n")
    fig = targets.figures({}, sweeps, "")
    assert (fig["block_samples"], fig["default_block_samples"], fig["dask_default_block_pct"]) \
        == (256, 64, 83)
    table = targets.targets_table(fig, None).splitlines()
    dask = next(r for r in table if "Dask" in r)
    assert "89% by sweep time in blocks of 256 samples" in dask
    assert "at the default 64 samples a block (one pair) 83%" in dask
    assert "blocks of 256 samples)" in next(r for r in table if "10,000" in r)
