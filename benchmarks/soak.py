"""``gmd bench soak``: a worker's memory over a long run of objects, and whether it grows."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import psutil

from gmd.benchmarks import machine
from gmd.workers.corpus import demo_corpus
from gmd.workers.params import JobParams
from gmd.workers.pipeline import process_object

# Leaks planted by ``bench_soak(leak_bytes=...)``, to show that its check catches one.
_PLANTED: list[bytearray] = []


def bench_soak(
    n_objects: int = 500,
    warmup: int = 100,
    max_growth_mb: float = 10.0,
    leak_bytes: int = 0,
    seed: int = 0,
) -> dict[str, Any]:
    """Memory over a long run: annotate ``n_objects`` demo objects (the corpus cycled, a new
    seed each pass) in this one process, as a worker would without being recycled, and
    record its RSS after each.

    The trend is the least-squares slope of RSS against objects after ``warmup`` objects
    (caches and allocator arenas fill first); it passes when the slope, over 100 objects,
    stays under ``max_growth_mb``. ``leak_bytes`` keeps that many bytes per object alive on
    purpose: the same check must then fail.
    """
    if n_objects <= warmup + 2:
        raise ValueError(f"--objects must exceed the warm-up ({warmup}) by at least 3")
    # Small jobs: every stage runs (load, prepare, sample, metrics, trials, render, label),
    # so each has its chance to leak, at a few objects per second.
    params = JobParams.of(
        grid_step=0.025,
        angles=4,
        views=2,
        image_size=96,
        evaluator="provisional",  # the evaluator's own memory is covered by its loading once
    )
    corpus = demo_corpus()
    process = psutil.Process()
    rss, seconds = [], []
    started = time.perf_counter()
    for index in range(n_objects):
        entry = corpus[index % len(corpus)]
        run = params.with_options(seed=seed + index // len(corpus))
        process_object(entry, run, None)
        if leak_bytes:
            _PLANTED.append(bytearray(b"x" * leak_bytes))
        rss.append(process.memory_info().rss / 2**20)
        seconds.append(time.perf_counter() - started)
    steady = np.asarray(rss[warmup:])
    slope = float(np.polyfit(np.arange(len(steady)), steady, 1)[0])
    _PLANTED.clear()
    return {
        "benchmark": "soak",
        "machine": machine(),
        "objects": n_objects,
        "warmup": warmup,
        "seconds": round(seconds[-1], 1),
        "rss_mb": {
            "start": round(rss[0], 1),
            "after_warmup": round(rss[warmup], 1),
            "end": round(rss[-1], 1),
            "max": round(max(rss), 1),
        },
        "slope_mb_per_100_objects": round(slope * 100, 3),
        "max_growth_mb_per_100_objects": max_growth_mb,
        "flat": slope * 100 < max_growth_mb,
        "leak_bytes_per_object": leak_bytes,
        "samples": [round(v, 1) for v in rss],
    }
