"""The drivers' task queue: bounded work in flight, results as they finish, retries, stops."""

import time

import pytest

from gmd.services.raytasks import BoundedTasks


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
