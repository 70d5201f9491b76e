"""The lockstep engine: lanes equal `simulate` to the bit and do not see their neighbours;
the tail-window metrics equal an independent computation. (The packed instructions of
its loop are checked by benchmarks/bench_engine.py: numba shows no assembly of cached
code, and a fresh compile takes minutes.)"""

import math

import numpy as np
import pytest

from ehvs_analysis import simulate
from ehvs_analysis._kernels import LANES
from ehvs_analysis.analysis.metrics import compute_metrics
from ehvs_analysis.controllers import CONTROLLERS
from ehvs_analysis.model.scenarios import SCENARIOS
from ehvs_analysis.overrides import apply_overrides
from ehvs_analysis.run import RunConfig
from ehvs_analysis.sweep.engine import COUNTERS, RUN_METRICS, SEGMENT_METRICS, run_block

SEED = 20


def _configs(n: int, seed: int = SEED) -> list[RunConfig]:
    """Mixed short runs: every controller kind, sign/sat/tanh, 1 or 4 RK4 steps a sample,
    noise or none, three lengths, and every fifth run with an unstable valve time constant
    (it diverges)."""
    rng = np.random.default_rng(seed)
    out = []
    names = list(CONTROLLERS)
    for i in range(n):
        c = names[i % len(names)]
        sets = [f"plant.bulk_modulus_pa={rng.uniform(2.4e8, 4.6e8)!r}",
                f"scenario.torque_steps=0:-0.7,{round(rng.uniform(0.2, 0.5), 3)!r}:"
                f"{rng.uniform(-2, -0.2)!r}",
                f"scenario.omega_noise_std_rad_s={0.05 if i % 3 else 0.0}",
                f"scenario.duration_s={[0.6, 0.55, 0.7][i % 3]}"]
        if i % 5 == 4:
            sets.append("plant.valve_time_constant_s=2e-5")
        if c != "pid":
            sets.append("dsc.switching=" + ["sat", "sign", "tanh"][(i // 4) % 3])
        if i % 4 == 1:
            sets.append("sim.max_substep_s=3e-5")
        if i % 2:
            sets.append("scenario.reference_steps=0:40,0.3:55")
        sc = SCENARIOS["torque-step"]
        out.append(apply_overrides(RunConfig(scenario=sc, controller=CONTROLLERS[c]()), sets))
    return out


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or np.float64(a).tobytes() == np.float64(b).tobytes()


def _check_row(res, i: int, cfg: RunConfig) -> None:
    run = simulate(config=cfg)
    m = compute_metrics(run).to_dict()
    assert res.status[i] == run.status, i
    for name in RUN_METRICS:
        want = math.nan if m[name] is None else m[name]
        assert _same(float(res.metrics[name][i]), float(want)), (SEED, i, name)
    for name in COUNTERS:
        assert res.metrics[name][i] == run.counters[name], (i, name)
    for j, seg in enumerate(m["segments"]):
        assert res.segments[f"seg{j}.kind"][i] == seg["kind"]
        for name in SEGMENT_METRICS:
            want = math.nan if seg[name] is None else seg[name]
            assert _same(float(res.segments[f"seg{j}.{name}"][i]), float(want)), (i, j, name)
    assert res.segments[f"seg{len(m['segments'])}.kind"][i] == ""


def test_every_lane_equals_simulate_to_the_bit():
    configs = _configs(24)
    res = run_block(configs, 4)
    assert {"ok", "failed"} <= set(res.status)
    for i, cfg in enumerate(configs):
        _check_row(res, i, cfg)


def test_a_lane_does_not_see_its_neighbours():
    """A run alone (its lane group filled with repeats of it) and among runs that
    diverge or end earlier gives the same row."""
    configs = _configs(2 * LANES + 3, seed=7)
    target = configs[0]
    alone = run_block([target], 3)
    crowd = run_block([*configs[1:], target], 3)
    for name in (*RUN_METRICS, *COUNTERS):
        assert _same(float(alone.metrics[name][0]), float(crowd.metrics[name][-1])), name
    for name, col in alone.segments.items():
        if name.endswith(".kind"):
            assert col[0] == crowd.segments[name][-1]
        else:
            assert _same(float(col[0]), float(crowd.segments[name][-1])), name


def _tail_reference(run, ts: float) -> dict[str, float]:
    """The tail-window statistics computed again from the channels with numpy."""
    n = len(run)
    m = max(1, min(n, round(0.2 / ts)))
    e = (run["omega_rad_s"] - run["omega_ref_rad_s"])[n - m:]
    ref_end = float(run["omega_ref_rad_s"][-1])
    h = 1e-3 * max(abs(ref_end), 1.0)
    direction, ext, rev = 0, e[0], 0
    for x in e[1:]:
        if direction == 0:
            if x - ext > h:
                direction, ext = 1, x
            elif ext - x > h:
                direction, ext = -1, x
        elif direction > 0:
            if x > ext:
                ext = x
            elif ext - x > h:
                direction, ext, rev = -1, x, rev + 1
        elif x < ext:
            ext = x
        elif x - ext > h:
            direction, ext, rev = 1, x, rev + 1
    umax = run.config.params.max_voltage_v
    return {"tail_mean_error_rad_s": math.fsum(e) / m, "tail_min_error_rad_s": float(e.min()),
            "tail_max_error_rad_s": float(e.max()), "tail_reference_rad_s": ref_end,
            "tail_reversals": rev,
            "tail_saturated_samples": int(np.sum(np.abs(run["u_cmd_v"][n - m:]) >= umax))}


@pytest.mark.parametrize("controller,switching", [("pid", None), ("dsc", "sign"),
                                                  ("adaptive-dsc", "sat"), ("kf-dsc", "tanh")])
def test_tail_statistics_equal_a_numpy_computation(controller, switching):
    sets = ["scenario.omega_noise_std_rad_s=0.2", "scenario.duration_s=0.8",
            "scenario.torque_steps=0:-0.7,0.5:-1.4",
            "plant.max_voltage_v=2.5"]
    if switching:
        sets.append(f"dsc.switching={switching}")
    cfg = apply_overrides(RunConfig(scenario=SCENARIOS["torque-step"],
                                    controller=CONTROLLERS[controller]()), sets)
    run = simulate(config=cfg)
    got = compute_metrics(run)
    want = _tail_reference(run, cfg.settings.sample_time_s)
    for name, value in want.items():
        assert getattr(got, name) == pytest.approx(value, rel=1e-12, abs=1e-15), name
    if controller == "dsc":  # sign(): the pressure surface's switching term is always at its cap
        assert got.tail_authority_samples == round(0.2 / cfg.settings.sample_time_s)
        assert got.tail_reversals > 10  # it chatters
    if controller == "pid":
        assert got.tail_authority_samples == 0
    assert got.tail_radicand_clipped_samples == 0


def test_read_back_run_without_sample_counts_knows_no_clipping_only_when_none():
    run = simulate("constant", "dsc")
    bare = type(run)(channels=run.channels, config=run.config, status=run.status,
                     counters=run.counters)
    assert compute_metrics(bare).to_dict() == compute_metrics(run).to_dict()
    clipped = type(run)(channels=run.channels, config=run.config, status=run.status,
                        counters={**run.counters, "plant_radicand_clipped": 4})
    assert math.isnan(compute_metrics(clipped).tail_radicand_clipped_samples)


def test_a_block_lets_other_threads_run_while_it_computes():
    """The compiled block entry points release the GIL (numba ``nogil``): a dask worker's
    event loop (heartbeats, the next block's message) goes on while its task thread runs a
    block. A thread ticking every millisecond ticks during the compiled call; with the GIL
    held it could tick only between the two reads of its count (the call's Python edges)."""
    import threading

    from ehvs_analysis._kernels import GROWTH_RESOLUTION, SETTLING_BAND, engine_block
    from ehvs_analysis.simulation import new_scores, pack_runs
    from ehvs_analysis.sweep.engine import lane_groups

    cfg = RunConfig(scenario=SCENARIOS["torque-step"], controller=CONTROLLERS["pid"]())
    runs, prof, segs, noise = pack_runs([cfg] * 64)  # 64 runs of 2 s: ~0.05 CPU-s
    groups = lane_groups(runs)
    engine_block(groups[:1], runs, prof, segs, noise, SETTLING_BAND, GROWTH_RESOLUTION,
                 new_scores(len(runs.n), segs.index.shape[1]))  # compiled or loaded first
    ticks = [0]
    inside: list[int] = []
    done = threading.Event()

    def block() -> None:
        scores = new_scores(len(runs.n), segs.index.shape[1])
        before = ticks[0]
        engine_block(groups, runs, prof, segs, noise, SETTLING_BAND, GROWTH_RESOLUTION,
                     scores)
        inside.append(ticks[0] - before)
        done.set()

    thread = threading.Thread(target=block)
    thread.start()
    while not done.wait(0.001):
        ticks[0] += 1
    thread.join()
    assert inside[0] >= 5, inside  # 0, 1 or 2 with the GIL held


def test_lane_groups_put_runs_of_one_length_and_one_schedule_together():
    """A tuning generation's cases (one 3 s run, one noisy run, torque steps at one time
    on 16 plants), for two controller kinds, are grouped so that a group's lanes share
    their length, steps and noise wherever they can: in runs sorted by those, only a group
    that straddles two of them mixes (at most one such group per boundary). Each run is
    in a group (the padding repeats a group's last run), each group of one kind."""
    from ehvs_analysis.simulation import pack_runs
    from ehvs_analysis.sweep.engine import lane_groups
    from ehvs_analysis.tuning.objectives import build_controller, evaluation_configs

    configs = [c for name in ("dsc", "pid") for c in evaluation_configs(build_controller(name, {}))]
    runs, _, segs, noise = pack_runs(configs * 3)
    groups = lane_groups(runs, None, segs, noise)
    assert groups.shape[1] == LANES
    assert sorted(set(groups.ravel().tolist())) == list(range(len(runs.n)))

    def schedule(r: int) -> tuple:
        return int(runs.n[r]), tuple(segs.index[r].tolist()), bool(noise.row[r] >= 0)

    boundaries = 0
    for kind in set(runs.kind.tolist()):
        boundaries += len({schedule(r) for r in np.flatnonzero(runs.kind == kind)}) - 1
    for g in groups:
        assert len(set(runs.kind[g].tolist())) == 1
    mixed = sum(len({schedule(r) for r in g}) > 1 for g in groups)
    assert 0 < mixed <= boundaries, (mixed, boundaries)
