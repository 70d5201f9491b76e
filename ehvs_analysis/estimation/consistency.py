"""Filter consistency: NEES against the truth and its chi-square interval."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy.stats import chi2

from ..io.json_safe import json_safe
from ..run import Run
from ..segments import segment_starts
from .files import TorqueEstimate
from .noise import TRANSIENT_S, EstimationInputError

# ---------------------------------------------------------------------------
# Consistency


@dataclass(frozen=True)
class NeesSummary:
    """Time-mean NEES over a window, against its 95 % chi-square interval.

    Attributes
    ----------
    states : tuple of str
        The states in the error vector (run channel names).
    dof : int
        Their number: the expected NEES of an honest filter.
    window : str
        ``"all"`` (whole run) or ``"steady"`` (outside the transient after changes).
    samples : int
        Estimates in the window.
    effective_samples : float
        samples / integrated autocorrelation time of the NEES sequence.
    mean : float
        Time mean of the NEES.
    lower_95, upper_95 : float
        Two-sided 95 % interval of that mean for an honest filter,
        chi2.ppf(0.025 / 0.975, N_eff dof) / N_eff.
    fraction_below_95 : float
        Fraction of samples whose NEES is below chi2.ppf(0.95, dof) (0.95 if honest).
    """

    states: tuple[str, ...]
    dof: int
    window: str
    samples: int
    effective_samples: float
    mean: float
    lower_95: float
    upper_95: float
    fraction_below_95: float

    @property
    def consistent(self) -> bool:
        """Whether the mean lies inside its 95 % interval."""
        return bool(self.lower_95 <= self.mean <= self.upper_95)

    @property
    def verdict(self) -> str:
        """``"honest"``, ``"overconfident"`` (mean above) or ``"pessimistic"`` (below)."""
        if self.mean > self.upper_95:
            return "overconfident"
        if self.mean < self.lower_95:
            return "pessimistic"
        return "honest"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (NaN as None)."""
        d = json_safe(asdict(self))
        d["verdict"] = self.verdict
        return d


def _integrated_autocorrelation(x: np.ndarray) -> float:
    """1 + 2 sum of the autocorrelation up to its first non-positive lag (>= 1)."""
    x = np.asarray(x, dtype=float) - np.mean(x)
    n = len(x)
    var = float(np.dot(x, x))
    if n < 4 or var <= 0.0:
        return 1.0
    nfft = 1 << (2 * n - 1).bit_length()
    f = np.fft.rfft(x, nfft)
    acf = np.fft.irfft(f * np.conj(f), nfft)[:n] / var
    neg = np.nonzero(acf[1:] <= 0.0)[0]
    stop = int(neg[0]) + 1 if neg.size else n
    return max(1.0, 1.0 + 2.0 * float(np.sum(acf[1:stop])))


def _nees_window(nees: np.ndarray, states: tuple[str, ...], window: str) -> NeesSummary | None:
    nees = nees[np.isfinite(nees)]
    if nees.size < 2:
        return None
    dof = len(states)
    tau = _integrated_autocorrelation(nees)
    neff = nees.size / tau
    return NeesSummary(
        states=states, dof=dof, window=window, samples=int(nees.size),
        effective_samples=float(neff), mean=float(np.mean(nees)),
        lower_95=float(chi2.ppf(0.025, neff * dof) / neff),
        upper_95=float(chi2.ppf(0.975, neff * dof) / neff),
        fraction_below_95=float(np.mean(nees <= chi2.ppf(0.95, dof))),
    )


def nees_sequence(run: Run, est: TorqueEstimate, states: tuple[str, ...]) -> np.ndarray:
    """Per-sample NEES of ``states`` (a subset of ``est.state_names``) against the run's truth."""
    if est.states is None or est.covariances is None:
        return np.full(len(est), np.nan)
    missing = [s for s in states if s not in run]
    if missing:
        raise EstimationInputError(
            f"run {run.name} lacks the truth channel(s) {', '.join(missing)} to score against"
        )
    sel = [est.state_names.index(s) for s in states]
    truth = np.column_stack([np.asarray(run[s], dtype=float)[est.sample_index] / est.state_scale[i]
                             for s, i in zip(states, sel, strict=True)])
    err = est.states[:, sel] - truth
    cov = est.covariances[:, sel][:, :, sel]
    out = np.full(len(err), np.nan)
    ok = np.all(np.isfinite(err), axis=1) & np.all(np.isfinite(cov), axis=(1, 2))
    if np.any(ok):
        sol = np.linalg.solve(cov[ok], err[ok][:, :, None])[:, :, 0]
        out[ok] = np.sum(err[ok] * sol, axis=1)
    return out


def nees_summary(
    run: Run, est: TorqueEstimate, *, transient_s: float = TRANSIENT_S
) -> dict[str, NeesSummary]:
    """NEES of the torque and of the full state, over the run and outside transients.

    Parameters
    ----------
    run : Run
        The run the estimate came from (its truth channels).
    est : TorqueEstimate
        An estimate with states and covariances.
    transient_s : float
        Window after t = 0 and after each reference or torque change left out of the
        ``"steady"`` means (s); the same window after each torque step (t > 0) is the
        ``"after_step"`` window, and everything else the ``"outside_step"`` one, so
        that what the unmodelled step does to the whole-run mean shows apart.

    Returns
    -------
    dict
        Keys ``torque``, ``torque_steady``, ``torque_after_step``,
        ``torque_outside_step``, and the same four for ``state`` (only those that
        apply: an estimate without covariance gives an empty dict; the adaptive law has
        none; a run without a torque step has no ``after_step``).
    """
    out: dict[str, NeesSummary] = {}
    if est.states is None or "torque_nm" not in est.state_names:
        return out
    t = est["t_s"]
    steady = np.ones(len(t), dtype=bool)
    for tc, _ in segment_starts(run.config.scenario):
        steady &= ~((t >= tc - 1e-12) & (t < tc + transient_s))
    after = np.zeros(len(t), dtype=bool)
    for tc in sorted({float(s[0]) for s in run.config.scenario.torque_steps if s[0] > 0}):
        after |= (t >= tc - 1e-12) & (t < tc + transient_s)
    groups = {"torque": ("torque_nm",)}
    if len(est.state_names) > 1:
        groups["state"] = est.state_names
    windows = [("", np.ones(len(t), dtype=bool), "all"), ("_steady", steady, "steady")]
    if after.any():
        windows += [("_after_step", after, "after_step"), ("_outside_step", ~after,
                                                             "outside_step")]
    for key, states in groups.items():
        seq = nees_sequence(run, est, states)
        for suffix, mask, window in windows:
            s = _nees_window(seq[mask], states, window)
            if s is not None:
                out[key + suffix] = s
    return out


