"""Memory stays flat: worker RSS over a long run of objects shows no growth trend, and the
same check fails for a run that leaks on purpose. The 500-object run is marked slow
(`pytest -m slow tests/test_soak.py`); CI runs the shorter one.

Each run is `gmd bench soak` in its own process, as a worker is: in this long-lived test
process, memory freed by earlier tests would absorb a leak without a rise in RSS.
"""

import json
import subprocess
import sys

import pytest


def _soak(*args):
    run = subprocess.run(
        [sys.executable, "-m", "gmd.services.cli", "bench", "soak", *args],
        capture_output=True,
        text=True,
        timeout=1800,
    )
    report = json.loads(run.stdout)
    assert run.returncode == (0 if report["flat"] else 1), run.stderr[-2000:]
    return report


def test_rss_is_flat_over_a_run_of_objects():
    # Ten passes over the 15 demo objects; the first six fill caches and allocator arenas.
    report = _soak("--objects", "150", "--warmup", "90")
    assert report["flat"], report
    assert report["slope_mb_per_100_objects"] < 10


def test_the_check_catches_a_leak_of_a_megabyte_per_object():
    report = _soak("--objects", "40", "--warmup", "10", "--leak-bytes", str(1 << 20))
    assert not report["flat"]
    # The planted leak is 100 MB per 100 objects; the measured slope finds most of it.
    assert report["slope_mb_per_100_objects"] > 80


@pytest.mark.slow
def test_rss_is_flat_over_five_hundred_objects():
    report = _soak("--objects", "600", "--warmup", "100")
    assert report["flat"], report
