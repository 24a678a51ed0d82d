"""Time budgets for long runs on preemptible machines: stop cleanly, rerun to continue.

A long binary (collection, training, the experiments) takes ``--time_budget_s``. The
library checks its ``Deadline`` only between chunks of work, after the chunk's results
are saved, and raises ``BudgetExceeded``; the binary then exits with ``EXIT_RERUN`` (75,
``EX_TEMPFAIL``: "try again"), and rerunning the same command resumes from what was saved.
A finished run exits 0 and a failure with any other status, so a job script can loop:

    until python -m experiments.passive ... --time_budget_s=3600; [ $? -ne 75 ]; do :; done
"""

from __future__ import annotations

import dataclasses
import time

EXIT_RERUN = 75


class BudgetExceeded(Exception):
    """The time budget ran out between chunks; rerunning the same command continues."""


@dataclasses.dataclass(frozen=True)
class Deadline:
    """A wall-clock deadline (``time.time()`` seconds), or none (``at=None``)."""

    at: float | None = None

    @classmethod
    def after(cls, budget_s: float | None) -> Deadline:
        """A deadline ``budget_s`` seconds from now; ``None`` or 0 means no deadline."""
        if budget_s is not None and budget_s < 0:
            raise ValueError(f"time budget must be >= 0 seconds, got {budget_s}")
        return cls(time.time() + budget_s if budget_s else None)

    def expired(self) -> bool:
        return self.at is not None and time.time() > self.at

    def check(self) -> None:
        """Raises ``BudgetExceeded`` once the deadline has passed."""
        if self.expired():
            raise BudgetExceeded


NO_DEADLINE = Deadline()


def format_duration(seconds: float) -> str:
    """``75`` -> ``"1m15s"``, ``5400`` -> ``"1h30m"``: for progress lines and ETAs."""
    s = int(round(max(seconds, 0.0)))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"
