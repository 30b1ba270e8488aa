"""Memory stays flat: worker RSS over a long run of objects shows no growth trend, and the
same check fails for a run that leaks on purpose: the soak family, which `make test` runs
and `make test-fast` leaves out.

Each run is `gmd bench soak` in its own process, as a worker is: in this long-lived test
process, memory freed by earlier tests would absorb a leak without a rise in RSS.
"""

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.soak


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


def test_the_check_catches_a_leak_of_a_megabyte_per_object():
    report = _soak("--objects", "40", "--warmup", "10", "--leak-bytes", str(1 << 20))
    assert not report["flat"]
    # The planted leak is 100 MB per 100 objects; the measured slope finds most of it.
    assert report["slope_mb_per_100_objects"] > 80


def test_rss_is_flat_over_a_hundred_and_twenty_objects():
    # Ten passes over the 15 demo objects; the first thirty fill caches and allocator
    # arenas, the trend is measured over the last hundred and twenty. The long run, 600
    # objects, is a benchmark (`gmd bench soak --objects 600`, BENCHMARKS.md): four minutes
    # of the suite's time for the same check.
    report = _soak("--objects", "150", "--warmup", "30")
    assert report["flat"], report
    assert report["slope_mb_per_100_objects"] < 10
