"""`propwatch analyze` throughput: one 5 Hz log, and many logs batched as one fleet.

    python tools/bench_analyze.py [--fixes 18000] [--tile 1] [--logs 100] [--log-s 600] [--cache DIR]

Both go through the CLI's own functions (``services.offline.read_logs`` and ``analyze_logs``,
as ``run_analyze`` calls them), on CSV logs simulated once (``simulate_fleet``: otter, s-turn,
the typical receiver, a port fault on every other log) and cached in a temp directory. Prints
one JSON object: per case the fixes, logs, wall and CPU seconds of the analysis (reading the
CSVs apart, ``read_s``), fixes per wall and per CPU second, the share of the analysis spent
inside the twin (``TwinGroup.feed`` and ``command``), the load average before and after, and
the target (20 000 fixes/s for one log, 200 000 batched) with whether it was met (``--tile 24``:
the single log is the simulated one 24 times end to end on one clock, so a 1 h log makes a
24 h one, and ``with_read_s`` is how long it takes from its file; the vessel jumps back to
its start at each seam, which the twin takes as it would a receiver's jump); and apart
from the cases, the CPU of loading the compiled loops (``warm_up_cpu_s``, once a process).
"""

import argparse
import csv
import json
import os
import tempfile
import time
from pathlib import Path

from machine import describe

from services.offline import analyze_logs, read_logs
from services.profile import load_profile
from services.sim.receiver import RECEIVERS
from services.sim.scenarios import parse_fault, s_turn_path
from services.sim.simulator import LOG_COLUMNS, SimConfig, simulate_fleet
from services.twin.fleet import warm_up
from services.twin.otter_params import OtterParams
from services.twin.twin import TwinGroup

RATE_HZ = 5.0
TARGETS = {"single": 20_000, "batched": 200_000}  # fixes per second (the issue)


def tiled_log(path: Path, times: int) -> Path:
    """The log ``times`` times end to end, its clock running on across each seam."""
    if times == 1:
        return path
    out = path.with_name(f"{path.stem}-x{times}.csv")
    if out.exists():
        return out
    with open(path, newline="") as f:
        header, *rows = list(csv.reader(f))
    t = header.index("t_s")
    span = float(rows[-1][t]) - float(rows[0][t]) + 1.0 / RATE_HZ
    tmp = out.with_suffix(".tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        for k in range(times):
            writer.writerows(row[:t] + [repr(float(row[t]) + k * span)] + row[t + 1 :] for row in rows)
    tmp.rename(out)
    return out


def simulated_logs(cache: Path, n_logs: int, duration_s: float) -> list[Path]:
    """n_logs CSV logs of duration_s at 5 Hz, simulated together once and kept in ``cache``."""
    d = cache / f"{n_logs}x{duration_s:g}s"
    paths = [d / f"v{i:04d}.csv" for i in range(n_logs)]
    if all(p.exists() for p in paths):
        return paths
    d.mkdir(parents=True, exist_ok=True)
    configs = [
        SimConfig(
            waypoints=s_turn_path(length_m=duration_s * 2.5 + 200.0),
            duration_s=duration_s,
            faults=[parse_fault(f"port:0.3@{duration_s / 3:g}")] if i % 2 else [],
            gnss=RECEIVERS["typical"],
            seed=i,
        )
        for i in range(n_logs)
    ]
    for path, log in zip(paths, simulate_fleet(configs)):
        tmp = path.with_suffix(".tmp")
        with open(tmp, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(LOG_COLUMNS)
            writer.writerows(zip(*(log[c].tolist() for c in LOG_COLUMNS)))
        tmp.rename(path)
    return paths


class TwinClock:
    """Seconds spent inside ``twin``'s feed and command (TwinGroup's, or Twin's) while installed."""

    def __init__(self, twin=TwinGroup) -> None:
        self.twin, self.seconds = twin, 0.0
        self._saved = {}

    def __enter__(self):
        for name in ("feed", "command"):
            original = self._saved[name] = getattr(self.twin, name)
            setattr(self.twin, name, self._timed(original))
        return self

    def __exit__(self, *exc) -> None:
        for name, original in self._saved.items():
            setattr(self.twin, name, original)

    def _timed(self, method):
        clock = self

        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return method(*args, **kwargs)
            finally:
                clock.seconds += time.perf_counter() - start

        return timed


def run_case(case: str, paths: list[Path]) -> dict:
    profile = load_profile(None)
    load_before = os.getloadavg()
    start = time.perf_counter()
    logs = read_logs(paths, profile)
    read_s = time.perf_counter() - start
    fixes = sum(len(log.fixes) for log in logs)
    with TwinClock() as twin:
        wall0, cpu0 = time.perf_counter(), time.process_time()
        analyze_logs(logs, "auto", OtterParams(), 0.0)
        wall_s, cpu_s = time.perf_counter() - wall0, time.process_time() - cpu0
    failed = [str(log.path) for log in logs if log.result is None]
    if failed:
        raise SystemExit(f"bench_analyze: not analyzed: {failed}")
    target = TARGETS[case]
    return {
        "case": case,
        "fixes": fixes,
        "logs": len(paths),
        "wall_s": round(wall_s, 3),
        "cpu_s": round(cpu_s, 3),
        "read_s": round(read_s, 3),
        "fixes_per_s": round(fixes / wall_s),
        "fixes_per_cpu_s": round(fixes / cpu_s),
        "cpu_us_per_fix": round(1e6 * cpu_s / fixes, 2),
        "fixes_per_s_with_read": round(fixes / (wall_s + read_s)),
        "with_read_s": round(wall_s + read_s, 3),
        "twin_share": round(twin.seconds / wall_s, 3),
        "outside_twin_us_per_fix": round(1e6 * (wall_s - twin.seconds) / fixes, 2),
        "loadavg": [round(v, 2) for v in load_before],
        "loadavg_after": [round(v, 2) for v in os.getloadavg()],
        "target_fixes_per_s": target,
        "meets_target": fixes / wall_s >= target,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fixes", type=int, default=int(3600 * RATE_HZ), help="fixes of the single log (1 h)")
    parser.add_argument("--logs", default="100", help="batched fleet sizes, comma-separated")
    parser.add_argument("--log-s", type=float, default=600.0, help="each batched log's duration, s")
    parser.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "propwatch-bench-analyze"))
    parser.add_argument("--tile", type=int, default=1, help="the single log this many times end to end")
    parser.add_argument("--skip-single", action="store_true")
    args = parser.parse_args()
    cache = Path(args.cache)
    cpu0 = time.process_time()
    warm_up()  # the compiled loops loaded once a process (the CLI pays it on its first call), reported apart
    warm_up_cpu_s = time.process_time() - cpu0
    cases = []
    if not args.skip_single:
        (one,) = simulated_logs(cache, 1, args.fixes / RATE_HZ)
        cases.append(run_case("single", [tiled_log(one, args.tile)]))
    for n in (int(v) for v in args.logs.split(",") if v):
        cases.append(run_case("batched", simulated_logs(cache, n, args.log_s)))
    print(
        json.dumps(
            {
                **describe(),
                "warm_up_cpu_s": round(warm_up_cpu_s, 3),
                "cases": cases,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
