"""Ray for the drivers: joining or starting a cluster, and tasks with bounded work in flight.

Jobs (one task per shard) and reference sets (one task per object) submit through one
``BoundedTasks`` queue: at most ``max_in_flight`` tasks wait on the cluster at a time and
results come back as they finish (``ray.wait``), never with ``ray.get`` in a loop.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

T = TypeVar("T")

# The object store holds only task arguments put once (the job parameters) and summaries.
LOCAL_OBJECT_STORE_BYTES = 256 * 1024 * 1024


def init_ray(workers: int | None, address: str | None) -> None:
    """Join the cluster at ``address``, or start a local Ray with ``workers`` CPUs."""
    import ray

    if ray.is_initialized():
        return
    if address:
        ray.init(address=address, log_to_driver=False)
        return
    ray.init(
        num_cpus=workers or os.cpu_count(),
        include_dashboard=False,
        log_to_driver=False,
        object_store_memory=LOCAL_OBJECT_STORE_BYTES,
    )


def default_in_flight() -> int:
    """Two tasks per CPU of the cluster: one running, one ready to start."""
    import ray

    return 2 * max(1, int(ray.cluster_resources().get("CPU", 1)))


@dataclass
class Finished(Generic[T]):
    """A task that ended: its item and either its value or the error it raised."""

    item: T
    value: Any = None
    error: Exception | None = None


class BoundedTasks(Generic[T]):
    """Items submitted as Ray tasks, at most ``max_in_flight`` at a time.

    Parameters
    ----------
    submit : turns an item into the ObjectRef of its task (and may record that it started)
    max_in_flight : tasks submitted and not yet collected, at most
    """

    def __init__(self, submit: Callable[[T], Any], max_in_flight: int):
        if max_in_flight < 1:
            raise ValueError(f"max_in_flight must be at least 1, got {max_in_flight}")
        self.submit = submit
        self.max_in_flight = max_in_flight
        self._waiting: deque[T] = deque()
        self._in_flight: dict[Any, T] = {}

    def put(self, item: T, first: bool = False) -> None:
        """Queue an item; ``first`` puts it ahead of the others (a retry)."""
        if first:
            self._waiting.appendleft(item)
        else:
            self._waiting.append(item)

    def __len__(self) -> int:
        return len(self._waiting) + len(self._in_flight)

    def cancel(self) -> None:
        """Cancel what is in flight and forget what waits."""
        import ray

        for ref in self._in_flight:
            ray.cancel(ref, force=True)
        self._in_flight.clear()
        self._waiting.clear()

    def finished(self, stop: Callable[[], bool] | None = None) -> Iterator[Finished[T]]:
        """Tasks as they end, topping up the work in flight before each wait.

        Items put while iterating (retries) are run too. When ``stop`` returns True the
        tasks in flight are cancelled and iteration ends.
        """
        import ray

        while self:
            if stop is not None and stop():
                self.cancel()
                return
            while self._waiting and len(self._in_flight) < self.max_in_flight:
                item = self._waiting.popleft()
                self._in_flight[self.submit(item)] = item
            ready, _ = ray.wait(list(self._in_flight), num_returns=1)
            for ref in ready:
                item = self._in_flight.pop(ref)
                try:
                    value = ray.get(ref)
                except Exception as error:  # the task failed: the caller decides what next
                    yield Finished(item, error=error)
                else:
                    yield Finished(item, value)
