"""The machine a benchmark figure ran on, in numbers: its speed today and its load.

The same 2-core VM has run a plain Python loop at 70-110 ns an iteration one day and 410-460 ns
another (host contention outside it), so every benchmark prints ``python_loop_ns`` beside its
figures: two figures compare only at a like speed, or scaled by it.
"""

import os
import platform
import time


def python_loop_ns(iterations: int = 2_000_000) -> float:
    """CPU nanoseconds of one iteration of ``s += i`` over a range: the interpreter's speed now."""
    start, s = time.process_time(), 0
    for i in range(iterations):
        s += i
    return round((time.process_time() - start) / iterations * 1e9, 1)


def describe() -> dict:
    """What the figures ran on: platform, cores, versions, the loop speed and the load average."""
    import numba
    import numpy

    return {
        "machine": f"{platform.machine()} {os.cpu_count()} cpu",
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "numba": numba.__version__,
        "python_loop_ns": python_loop_ns(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
    }
