"""Time on a worker: a per-object wall-time limit, and stage timings for the benchmarks.

``time_limit`` is a signal timer of the worker process itself, outside the preparation's
sandbox, so it stops any stage. ``StageTimes`` collects the wall seconds of the pipeline's
stages as values, for ``gmd bench pipeline``.
"""

from __future__ import annotations

import signal
import threading
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field


class ObjectTimeout(Exception):
    """An object took longer than its job's per-object limit."""


@contextmanager
def time_limit(seconds: float | None) -> Iterator[None]:
    """Raise ``ObjectTimeout`` in this process if the block runs longer than ``seconds``.

    Only the main thread gets signals: elsewhere (the API's worker threads) the block runs
    unlimited.
    """
    if not seconds or threading.current_thread() is not threading.main_thread():
        yield
        return

    def expire(signum, frame):
        raise ObjectTimeout(f"took longer than {seconds:g} s, the job's limit per object")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


@dataclass
class StageTimes:
    """Wall seconds of an object's stages, and of the metric groups the evaluator asked for.

    Attributes
    ----------
    stages : Counter stage -> seconds; ``labelling`` is the evaluator's whole decision,
        the metric groups it asked for included
    groups : Counter group -> seconds of computing that group (the store's count)
    """

    stages: Counter[str] = field(default_factory=Counter)
    groups: Counter[str] = field(default_factory=Counter)

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Add the wall time of the block to ``stages[name]``."""
        started = time.perf_counter()
        try:
            yield
        finally:
            self.stages[name] += time.perf_counter() - started

    @property
    def evaluator_own(self) -> float:
        """Seconds the evaluator spent itself: labelling beyond the groups it asked for."""
        return max(self.stages["labelling"] - sum(self.groups.values()), 0.0)

    def flat(self) -> dict[str, float]:
        """One mapping of every stage and group: what ``gmd bench pipeline`` reports, with
        ``evaluator`` the evaluator's own seconds in place of the labelling stage (a group
        also timed as a stage, such as contacts, counts both)."""
        seconds = Counter({k: v for k, v in self.stages.items() if k != "labelling"})
        seconds["evaluator"] = self.evaluator_own
        seconds.update(self.groups)
        return dict(seconds)
