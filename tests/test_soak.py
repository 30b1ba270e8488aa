"""Memory stays flat: worker RSS over a long run of objects shows no growth trend, and the
same check fails for a run that leaks on purpose. The 500-object run is marked slow
(`pytest -m slow tests/test_soak.py`); CI runs the shorter one."""

import pytest

from gmd.services.bench import bench_soak


def test_rss_is_flat_over_a_run_of_objects():
    # Ten passes over the 15 demo objects; the first six fill caches and allocator arenas.
    report = bench_soak(n_objects=150, warmup=90)
    assert report["flat"], report
    assert report["slope_mb_per_100_objects"] < 10


def test_the_check_catches_a_leak_of_a_megabyte_per_object():
    report = bench_soak(n_objects=40, warmup=10, leak_bytes=1 << 20)
    assert not report["flat"]
    # The planted leak is 100 MB per 100 objects; the measured slope finds most of it.
    assert report["slope_mb_per_100_objects"] > 80


@pytest.mark.slow
def test_rss_is_flat_over_five_hundred_objects():
    report = bench_soak(n_objects=600, warmup=100)
    assert report["flat"], {k: v for k, v in report.items() if k != "samples"}
