"""Simulator throughput: V vessels stepped together by ``simulate_fleet``.

    python tools/bench_sim.py [--sizes 1,10,100] [--seconds 120] [--sea moderate] [--receiver typical]

Prints a JSON list, one object per fleet size: vessels, sim_seconds (each vessel's run),
wall_s and cpu_s of the whole batch, and vessel_seconds_per_cpu_s (vessels x sim_seconds /
cpu_s: simulated vessel time per second of CPU). The vessels differ (seed, path, a fault on
some), as in a campaign.
"""

import argparse
import json
import time

from services.sim.receiver import RECEIVERS
from services.sim.scenarios import lawnmower_path, parse_fault, s_turn_path
from services.sim.sea import SEA_STATES
from services.sim.simulator import SimConfig, simulate_fleet


def fleet(vessels: int, seconds: float, sea: str, receiver: str) -> list[SimConfig]:
    paths = (lawnmower_path(), s_turn_path())
    return [
        SimConfig(
            paths[v % 2],
            duration_s=seconds,
            faults=[parse_fault("port:0.3@30")] if v % 3 == 0 else [],
            sea=SEA_STATES[sea],
            gnss=RECEIVERS[receiver],
            seed=v,
        )
        for v in range(vessels)
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1,10,100", help="fleet sizes, comma-separated")
    parser.add_argument("--seconds", type=float, default=120.0, help="simulated seconds per vessel")
    parser.add_argument("--sea", choices=sorted(SEA_STATES), default="moderate")
    parser.add_argument("--receiver", choices=sorted(RECEIVERS), default="typical")
    args = parser.parse_args()
    results = []
    for vessels in (int(v) for v in args.sizes.split(",")):
        configs = fleet(vessels, args.seconds, args.sea, args.receiver)
        wall, cpu = time.perf_counter(), time.process_time()
        simulate_fleet(configs)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        results.append(
            {
                "vessels": vessels,
                "sim_seconds": args.seconds,
                "wall_s": round(wall, 2),
                "cpu_s": round(cpu, 2),
                "vessel_seconds_per_cpu_s": round(vessels * args.seconds / cpu, 1),
            }
        )
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
