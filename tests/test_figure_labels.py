"""Figure labels against the data they draw.

Each figure's axis units and title numbers are checked against its inputs: every
line drawn under a label with a unit must be the input channel in that unit (a kPa
label over Pa data, off by 1e3, fails), and the numbers a title states must be the
run's. The figures are captured before saving (no PNG is compared).
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from ehvs_analysis import SCENARIOS, simulate

# channel -> (unit in a label, factor from the run's SI value)
UNITS = {"rad/s": 1.0, "V": 1.0, "N m": 1.0}


@pytest.fixture(scope="module")
def case_runs():
    sc = dataclasses.replace(SCENARIOS["torque-step"], duration_s=0.4,
                             torque_steps=((0.0, -0.7), (0.2, -1.4)))
    return {c: simulate(sc, c) for c in ("pid", "dsc", "adaptive-dsc")}


def capture(monkeypatch, module, name):
    figs = []
    monkeypatch.setattr(module, name, lambda fig, path: figs.append(fig) or str(path))
    return figs


def lines_of(ax):
    return [(ln.get_label(), np.asarray(ln.get_xdata(), float), np.asarray(ln.get_ydata(), float))
            for ln in ax.get_lines()]


def _matches(x, y, t, values):
    idx = np.searchsorted(t, x)
    return idx.size > 0 and np.all(idx < t.size) and np.allclose(y, values[idx], rtol=0,
                                                                   atol=1e-12, equal_nan=True)


def test_case_figure_axes_draw_their_channels_in_their_units(case_runs, monkeypatch, tmp_path):
    from ehvs_analysis.report import writer

    figs = capture(monkeypatch, writer, "save_figure")
    writer.plot_case("torque-step", case_runs, {}, tmp_path / "c.png")
    (fig,) = figs
    axes = np.array(fig.axes).reshape(4, 2)
    rows = {  # row: ylabel, the channel each controller's line is, in the label's unit
        0: ("speed (rad/s)", "omega_rad_s"),
        2: ("valve voltage u (V)", "u_v"),
    }
    for r, (label, channel) in rows.items():
        assert axes[r, 0].get_ylabel() == label
        unit = re.search(r"\(([^),]+)", label).group(1)
        for col in range(2):
            drawn = {lbl: (x, y) for lbl, x, y in lines_of(axes[r, col])}
            for ctrl, run in case_runs.items():
                x, y = drawn[ctrl]
                assert _matches(x, y, run["t_s"], run[channel] * UNITS[unit]), (label, ctrl)
    assert axes[3, 0].get_ylabel() == "torque (N m)"
    first = next(iter(case_runs.values()))
    for col in range(2):
        drawn = {lbl: (x, y) for lbl, x, y in lines_of(axes[3, col])}
        assert _matches(*drawn["true T_L"], first["t_s"], first["torque_nm"])
        assert axes[3, col].get_xlabel() == "time (s)"
        x, _ = drawn["true T_L"]
        assert x.min() >= 0.0 and x.max() <= first.scenario.duration_s  # seconds, not ms


def test_estimates_figure_title_states_the_runs_noise_and_the_band_is_labelled(
        monkeypatch, tmp_path):
    from ehvs_analysis.estimation import estimate_torque
    from ehvs_analysis.report import estimation_study

    sc = dataclasses.replace(SCENARIOS["torque-step"], duration_s=0.4,
                             torque_steps=((0.0, -0.7), (0.2, -1.4)),
                             omega_noise_std_rad_s=0.1, pressure_noise_std_pa=5e4)
    run = simulate(sc, "adaptive-dsc")
    figs = capture(monkeypatch, estimation_study, "save_png")
    estimation_study.plot_estimates(run, {"kf": estimate_torque(run, "kf")}, tmp_path / "e.png",
                                    zoom_s=0.1)
    (fig,) = figs
    top, zoom = fig.axes[:2]
    m = re.search(r"σω = ([\d.e+-]+) rad/s, σp = ([\d.e+-]+) kPa", top.get_title())
    assert m, top.get_title()
    assert float(m.group(1)) == pytest.approx(sc.omega_noise_std_rad_s)
    assert float(m.group(2)) * 1e3 == pytest.approx(sc.pressure_noise_std_pa)  # kPa means kPa
    assert top.get_ylabel() == zoom.get_ylabel() == "torque (N m)"
    drawn = {lbl: (x, y) for lbl, x, y in lines_of(top)}
    assert _matches(*drawn["true torque"], run["t_s"], run["torque_nm"])
    # the grey ±5 % band is drawn in the zoom, and its legend is there
    assert [t.get_text() for t in zoom.get_legend().get_texts()] == ["±5 % of the true torque"]
    assert "±2σ" in top.get_title() and "each estimate" in top.get_title()
