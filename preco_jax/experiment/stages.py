"""The resumable stage runner every experiment shares: a stage runs once, its record stays.

A workdir's finished stage ``name`` writes ``stages/<name>.json`` (its record and wall
time); a rerun skips it and returns the record. An unfinished stage resumes from its own
checkpoints, and its wall time adds up over the calls it took: a running clock keeps
``stages/<name>.partial.json`` current, so even a run killed without warning counts its
time to within ``clock_every_s``, and says every ``clock_every_s`` that the stage is still
running, so no stage is silent for longer. With a ``deadline``, a stage that ran in this call
is followed by ``deadline.check()``: a budgeted run stops at the first stage boundary after
its budget (a skipped stage spent nothing, so it never stops a rerun).
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable

from preco_jax import budget, io

Log = Callable[[str], None]


class _WallClock:
    """Keeps ``path`` (``{"wall_s": ...}``) current every ``every_s`` seconds while a stage
    runs, so a run killed mid-chunk (no ``except`` runs under SIGKILL or a machine's loss)
    still counts its time, to within ``every_s``, when the stage is resumed."""

    def __init__(self, path: str, spent: float, every_s: float, beat: Log | None = None):
        self.path, self.spent, self.t0, self.beat = path, spent, time.time(), beat
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, args=(every_s,), daemon=True)
        self._thread.start()

    def elapsed(self) -> float:
        return self.spent + time.time() - self.t0

    def _beat(self, every_s: float) -> None:
        while not self._stop.wait(every_s):
            io.write_json(self.path, {"wall_s": self.elapsed()})
            if self.beat is not None:
                self.beat(self.elapsed())

    def stop(self) -> float:
        """Stops the updates (none is in flight afterwards); returns the stage's wall time."""
        self._stop.set()
        self._thread.join()
        return self.elapsed()


class Stages:
    """Which stages of one seed are finished: ``stages/<name>.json`` holds each record."""

    def __init__(
        self,
        root: str,
        log: Log,
        clock_every_s: float = 30.0,
        deadline: budget.Deadline = budget.NO_DEADLINE,
    ):
        self.dir = os.path.join(root, "stages")
        os.makedirs(self.dir, exist_ok=True)
        self.log = log
        self.clock_every_s = clock_every_s
        self.deadline = deadline

    def _path(self, name: str) -> str:
        return os.path.join(self.dir, f"{name}.json")

    def done(self, name: str) -> bool:
        return os.path.exists(self._path(name))

    def record(self, name: str) -> dict:
        return io.read_json(self._path(name))

    def run(self, name: str, fn: Callable[[], dict | None]) -> dict:
        """``fn()``'s record, or the saved one when the stage finished earlier. The wall
        time adds up over the calls a budgeted, failed or killed run needed."""
        if self.done(name):
            rec = self.record(name)
            self.log(f"[{name}] done earlier ({rec['wall_s']:.1f} s), skipping")
            return rec
        partial = os.path.join(self.dir, f"{name}.partial.json")
        spent = io.read_json(partial)["wall_s"] if os.path.exists(partial) else 0.0
        clock = _WallClock(
            partial,
            spent,
            self.clock_every_s,
            lambda s: self.log(f"[{name}] running, {s:.0f} s so far"),
        )
        try:
            info = fn() or {}
        except BaseException:
            io.write_json(partial, {"wall_s": clock.stop()})
            raise
        rec = {"wall_s": clock.stop(), "resumed": spent > 0, **info}
        io.write_json(self._path(name), rec)
        if os.path.exists(partial):
            os.unlink(partial)
        self.log(f"[{name}] finished in {rec['wall_s']:.1f} s")
        self.deadline.check()
        return rec
