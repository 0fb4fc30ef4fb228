"""AEKF throughput: vessel-steps per second, batched over V vessels and for one vessel.

    python tools/bench_twin.py --json [--sizes 1,100,10000] [--seconds 2]

Prints a JSON list, one object per model: batched_steps_per_s per fleet size (one bank stepping
all V vessels each call), scattered_steps_per_s (V vessels on every other slot of a bank, so
the step gathers and scatters), single_vessel_steps_per_s (one vessel a call: 100 vessels
in one bank, stepped one call each), twin_fixes_per_s (the per-vessel Twin facade:
validation, geodesy, GNSS inputs or thrust, the filter and the estimate) and fleet_fixes_per_s
per fleet size (the same work for V vessels a call of ``Fleet.feed``, as a worker runs it).
Every figure is per second of this process's CPU (time.process_time), not of the wall clock;
the machine's description (tools/machine.py) gives its speed that day and its load.
"""

import argparse
import json
import time

import numpy as np
from machine import describe

from services.twin.aekf import AekfBank
from services.twin.fleet import Fleet
from services.twin.models import MODELS
from services.twin.twin import Twin, TwinConfig


def _rate(run_once, units_per_call: int, seconds: float) -> float:
    """Calls run_once for `seconds` of this process's CPU (at least 3 calls); units per CPU
    second, so a figure holds on a busy machine (the twin runs on one thread)."""
    run_once()  # warm-up: the compiled loops load from the cache (or compile) on first use
    calls, start = 0, time.process_time()
    while calls < 3 or time.process_time() - start < seconds:
        run_once()
        calls += 1
    return units_per_call * calls / (time.process_time() - start)


def bench_bank(model_name: str, vessels: int, seconds: float, mode: str = "fleet") -> float:
    """mode: "fleet" steps all V vessels in one call; "scattered" steps V vessels that are every
    other slot of a bank of 2 V (a worker whose vessels' fixes do not all arrive together:
    gathered and scattered); "one" steps them one call each."""
    rng = np.random.default_rng(0)
    model = MODELS[model_name]()
    size = 2 * vessels if mode == "scattered" else vessels
    bank = AekfBank(model, TwinConfig(model=model_name).tuning, capacity=size)
    m, p = model.n_measured, len(model.theta_names)
    slots = np.array([bank.add(rng.normal(size=m)) for _ in range(size)])[:: size // vessels]
    y = rng.normal(size=(vessels, m))
    u = rng.normal(size=(vessels, p))
    dt = np.full(vessels, 0.2)
    if mode != "one":
        return _rate(lambda: bank.step(slots, y, u, dt), vessels, seconds)

    def each():
        for i in range(vessels):
            bank.step(slots[i : i + 1], y[i : i + 1], u[i : i + 1], dt[i : i + 1])

    return _rate(each, vessels, seconds)


def bench_twin(model_name: str, seconds: float) -> float:
    twin = Twin(TwinConfig(model=model_name))
    state = {"t": 0.0}

    commands = (690.0, 690.0) if model_name == "otter" else None  # the otter twin needs them

    def feed():
        t = state["t"] = state["t"] + 0.2
        twin.feed(t, 63.43 + 1e-6 * t, 10.40 + 2e-6 * t, 1.5, (10.0 * t) % 360.0, commands=commands)

    return _rate(feed, 1, seconds)


def bench_fleet(model_name: str, vessels: int, seconds: float) -> float:
    """Fixes per second through ``Fleet.feed`` for V vessels a call (and ``Fleet.command``
    for the otter model, a command per fix): the whole per-fix work as arrays."""
    fleet, names = Fleet(), [f"v{i}" for i in range(vessels)]
    for name in names:
        fleet.add(name, TwinConfig(model=model_name))
    lat0, state = 63.0 + 1e-3 * np.arange(vessels), {"t": 0.0}
    rpm = np.full(vessels, 690.0)

    def feed():
        t = state["t"] = state["t"] + 0.2
        times = np.full(vessels, t)
        if model_name == "otter":
            fleet.command(names, times - 0.01, rpm, rpm)
        fleet.feed(
            names,
            times,
            lat0 + 1e-6 * t,
            np.full(vessels, 10.40 + 2e-6 * t),
            np.full(vessels, 1.5),
            np.full(vessels, (10.0 * t) % 360.0),
        )

    return _rate(feed, vessels, seconds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print JSON (the only output format)")
    parser.add_argument("--sizes", default="1,100,10000", help="fleet sizes, comma-separated")
    parser.add_argument("--seconds", type=float, default=2.0, help="time per figure, s")
    args = parser.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    results = []
    for name in MODELS:
        results.append(
            {
                "model": name,
                "batched_steps_per_s": {str(v): round(bench_bank(name, v, args.seconds)) for v in sizes},
                "scattered_steps_per_s": {
                    str(v): round(bench_bank(name, v, args.seconds, "scattered")) for v in sizes if v > 1
                },
                "single_vessel_steps_per_s": round(bench_bank(name, 100, args.seconds, "one")),
                "twin_fixes_per_s": round(bench_twin(name, args.seconds)),
                "fleet_fixes_per_s": {str(v): round(bench_fleet(name, v, args.seconds)) for v in sizes},
                **describe(),
            }
        )
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
