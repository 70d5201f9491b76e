"""The engineering budgets the fronts are judged against, stated once.

They are not derived from today's default gains nor from the fronts:

``TV_CAPS_V``
    Valve-effort caps: total variation of u over the noisy ``torque-step`` case, in V,
    half-decade steps across the range the fronts span (tens of volts, a smooth command,
    to 1e5 V, a command chattering between its stops at every sample).
``ALPHA_FLOOR``
    The smallest balanced disk margin alpha of the loop linearized at the operating point
    (0.3: about +-2.6 dB and +-17 deg of simultaneous gain and phase variation). It is a
    constraint of the multi-seed tuning (`plants.PlantsJob`), so no front point is below it.
``FAIL_PCT``
    A held-out plant's run fails when its final error exceeds this % of the reference (or
    it leaves its plausibility bounds): the robustness sweep's failure line.
"""

from __future__ import annotations

__all__ = ["ALPHA_FLOOR", "FAIL_PCT", "TV_CAPS_V"]

TV_CAPS_V: tuple[float, ...] = (30.0, 100.0, 300.0, 1e3, 3e3, 1e4, 3e4, 1e5)
"""TV(u) caps (V), across the fronts' range."""
ALPHA_FLOOR = 0.3
"""Disk-margin floor (balanced alpha at the worst frequency), a tuning constraint."""
FAIL_PCT = 2.0
"""Final error (% of the reference) above which a run counts as failed."""
