"""``gmd bench``: measured speeds, memory and data quality, one module per benchmark.

Every benchmark prints JSON (or a table and a JSON report) and records the machine it ran
on; quote medians and ratios measured side by side in one run. This package registers its
own sub-commands (``commands.register``), so ``gmd.services.cli`` only dispatches to them.
"""

from __future__ import annotations

import os
import platform
import resource


def machine() -> str:
    """CPU model and core count, for the record next to every figure."""
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            for line in cpuinfo:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} cores"


def children_cpu_seconds() -> float:
    """CPU seconds of this process's children that have ended (the mesh sandbox's forks, which
    load and prepare): an object's CPU time is its process's plus its children's."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime
