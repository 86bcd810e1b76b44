"""Clocks for the :class:`~ippo_ctrl.hardware.ControlLoop`: the real one, and a simulated one for tests.

The loop keeps absolute deadlines ``t_k = t_0 + k T`` (no drift: a late cycle does not push the later ones)
and asks its clock to wait for each. :class:`RealClock` reads ``time.perf_counter`` and waits by sleeping
until shortly before the deadline, then spinning (``time.sleep`` alone wakes up 50-100 us late on a stock
Linux kernel). :class:`SimulatedClock` never sleeps: waiting jumps to the deadline, and work takes no time
unless something calls :meth:`SimulatedClock.advance` (a test's slow backend, say), so a test of the loop's
deadline accounting is exact and takes no wall time.
"""

from __future__ import annotations

import math
import time
from typing import Protocol

from ippo_ctrl.exceptions import ConfigurationError


class Clock(Protocol):
    """What the loop needs from a clock: the time [s] and a wait until an absolute time [s]."""

    def now(self) -> float:
        """The time now [s] (any fixed origin)."""
        ...

    def sleep_until(self, deadline_s: float) -> None:
        """Return at ``deadline_s`` [s] (or at once if it has passed)."""
        ...


class RealClock:
    """``time.perf_counter`` with sleep-then-spin waits.

    Args:
        spin_s: Spin (busy-wait) for the last ``spin_s`` [s] before a deadline instead of sleeping; 0 only
            sleeps. Larger values cost CPU time, smaller ones wake up later.
    """

    def __init__(self, spin_s: float = 3e-4) -> None:
        if not (isinstance(spin_s, int | float) and math.isfinite(spin_s) and spin_s >= 0):
            raise ConfigurationError(f"RealClock spin_s must be a finite number >= 0 [s]. Got: {spin_s!r}")
        self.spin_s = float(spin_s)

    def now(self) -> float:
        """``time.perf_counter()`` [s]."""
        return time.perf_counter()

    def sleep_until(self, deadline_s: float) -> None:
        """Sleep until ``spin_s`` before ``deadline_s`` [s], then spin until it."""
        remaining = deadline_s - time.perf_counter() - self.spin_s
        if remaining > 0:
            time.sleep(remaining)
        while time.perf_counter() < deadline_s:
            pass


class SimulatedClock:
    """A clock that only moves when told: :meth:`sleep_until` jumps to the deadline, :meth:`advance` adds time.

    Args:
        start_s: The time it starts at [s].
    """

    def __init__(self, start_s: float = 0.0) -> None:
        self.t_s = float(start_s)

    def now(self) -> float:
        """The simulated time [s]."""
        return self.t_s

    def sleep_until(self, deadline_s: float) -> None:
        """Jump to ``deadline_s`` [s] if it lies ahead; never back."""
        self.t_s = max(self.t_s, float(deadline_s))

    def advance(self, dt_s: float) -> None:
        """Let ``dt_s`` [s] pass (work that takes time: use as a backend's or a controller's ``sleep``)."""
        if not dt_s >= 0:
            raise ConfigurationError(f"SimulatedClock.advance needs dt_s >= 0 [s]. Got: {dt_s!r}")
        self.t_s += float(dt_s)
