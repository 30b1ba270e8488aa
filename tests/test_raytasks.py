"""The drivers' task queue: bounded work in flight, results as they finish, retries, stops."""

import time

import pytest

from gmd.services.raytasks import BoundedTasks, with_retries


@pytest.fixture
def slow_square(ray_session):
    @ray_session.remote(num_cpus=1)
    def square(x):
        time.sleep(0.05)
        if x < 0:
            raise ValueError(f"no square for {x}")
        return x * x

    return square


def test_at_most_the_limit_is_in_flight_and_every_item_comes_back(slow_square):
    submitted, collected, most = [], [], 0

    def submit(x):
        nonlocal most
        submitted.append(x)
        most = max(most, len(submitted) - len(collected))
        return slow_square.remote(x)

    tasks = BoundedTasks(submit, max_in_flight=3)
    for x in range(10):
        tasks.put(x)
    for finished in tasks.finished():
        assert finished.error is None and finished.value == finished.item**2
        collected.append(finished.item)
    assert sorted(collected) == list(range(10)) and most == 3 and len(tasks) == 0


def test_a_failed_task_can_be_put_again_first_and_a_stop_cancels_the_rest(slow_square):
    tasks = BoundedTasks(lambda x: slow_square.remote(x), max_in_flight=2)
    for x in (-1, 2, 3):
        tasks.put(x)
    errors, values = [], []
    for finished in tasks.finished():
        if finished.error is not None:
            errors.append(finished.item)
            if len(errors) == 1:
                tasks.put(-2, first=True)
        else:
            values.append(finished.value)
    assert errors == [-1, -2] and sorted(values) == [4, 9]

    for x in range(20):
        tasks.put(x)
    seen = []
    for finished in tasks.finished(stop=lambda: len(seen) >= 2):
        seen.append(finished.item)
    assert len(seen) == 2 and len(tasks) == 0
    with pytest.raises(ValueError, match="at least 1"):
        BoundedTasks(lambda x: x, max_in_flight=0)


def test_a_task_past_its_timeout_is_cancelled_and_reported(ray_session, slow_square):
    from gmd.services.raytasks import TaskTimedOut

    @ray_session.remote(num_cpus=1)
    def stall(seconds):
        time.sleep(seconds)
        return seconds

    tasks = BoundedTasks(lambda s: stall.remote(s), max_in_flight=2, timeout=2.0, poll=0.2)
    tasks.put(0.1)
    tasks.put(120.0)
    started = time.monotonic()
    outcomes = {f.item: f for f in tasks.finished()}
    assert time.monotonic() - started < 30  # not the 120 s the stalled task wanted
    assert outcomes[0.1].value == 0.1
    assert isinstance(outcomes[120.0].error, TaskTimedOut)
    assert "longer than 2 s" in str(outcomes[120.0].error)


def test_joining_a_cluster_is_retried_after_a_connection_failure_and_other_errors_are_not():
    tries, cleaned = [], []

    def flaky(failures, error=ConnectionAbortedError("Initialization failure from server")):
        def connect():
            tries.append(1)
            if len(tries) <= failures:
                raise error

        return connect

    with_retries(flaky(2), attempts=4, backoff=0.001, between=lambda: cleaned.append(1))
    assert len(tries) == 3 and len(cleaned) == 2
    tries.clear()
    with pytest.raises(ConnectionAbortedError):
        with_retries(flaky(9), attempts=3, backoff=0.001)
    assert len(tries) == 3
    tries.clear()
    with pytest.raises(ValueError):  # not a connection problem: no second try
        with_retries(flaky(9, ValueError("bad address")), attempts=3, backoff=0.001)
    assert len(tries) == 1


def test_workers_are_recycled_after_a_number_of_objects_not_of_tasks():
    from gmd.services.coordinator import OBJECTS_PER_WORKER, tasks_per_worker

    assert tasks_per_worker(1) == OBJECTS_PER_WORKER
    assert tasks_per_worker(4) == OBJECTS_PER_WORKER // 4
    assert tasks_per_worker(OBJECTS_PER_WORKER * 2) == 1  # a huge shard: one task a worker


def test_a_job_ends_in_shards_that_shrink_to_one_object():
    from gmd.services.coordinator import TAPER_WORKERS, shard_plan

    for count, size in [(200, 4), (201, 4), (300, 7), (2000, 64)]:
        objects = [f"object-{i}" for i in range(count)]
        plan = shard_plan(objects, size)
        assert [shard_id for shard_id, _ in plan] == [f"shard-{i:05d}" for i in range(len(plan))]
        assert [o for _, members in plan for o in members] == objects  # each once, in order
        sizes = [len(members) for _, members in plan]
        assert sizes[0] == size and sizes == sorted(sizes, reverse=True)
        assert sizes[-TAPER_WORKERS:] == [1] * TAPER_WORKERS
        # Only the end is smaller: at most the last TAPER_WORKERS x (K - 1) objects.
        tapered = sum(s for s in sizes if s < size)
        assert TAPER_WORKERS * (size - 1) - size < tapered <= TAPER_WORKERS * (size - 1)
    assert [len(m) for _, m in shard_plan(list(range(5)), 1)] == [1] * 5
    assert [len(m) for _, m in shard_plan(list(range(TAPER_WORKERS)), 4)] == [1] * TAPER_WORKERS
    assert shard_plan([], 4) == []
    with pytest.raises(ValueError, match="at least 1"):
        shard_plan(list(range(3)), 0)


def test_a_boxed_ref_is_fetched_once_per_worker_and_a_new_one_replaces_it(ray_session):
    from gmd.services.raytasks import fetch_once

    @ray_session.remote(num_cpus=1)
    def fetched(box):
        import os

        value = fetch_once(box[0])
        # Counts the calls that saw this very object: 1 every time if it were fetched anew.
        value["calls"] = value.get("calls", 0) + 1
        return os.getpid(), value["calls"], value["job"]

    first, second = ray_session.put({"job": 1}), ray_session.put({"job": 2})
    calls_by_worker = {}
    for pid, calls, job in ray_session.get([fetched.remote((first,)) for _ in range(8)]):
        assert job == 1
        calls_by_worker.setdefault(pid, []).append(calls)
    assert max(len(calls) for calls in calls_by_worker.values()) > 1  # a worker ran again
    for calls in calls_by_worker.values():
        assert sorted(calls) == list(range(1, len(calls) + 1))
    replaced = ray_session.get([fetched.remote((second,)) for _ in range(4)])
    assert {job for _, _, job in replaced} == {2}
