"""Time simulating the full thesis scenario (3600 s, 1 host + 9 wingmen, 100 Hz IMU).

Usage: ``python benchmarks/bench_simulate.py [SCENARIO] [--write FILE.npz]``. Target:
under 30 s on the 2-core reference machine. Prints per-stage and total wall times.
"""

from __future__ import annotations

import argparse
import time

from fgnav.measurements import save_dataset
from fgnav.scenario import load_scenario
from fgnav.sim import simulate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("scenario", nargs="?", default="thesis_8sats")
    ap.add_argument("--write", default=None, help="also time writing the dataset here")
    args = ap.parse_args()
    scenario = load_scenario(args.scenario)
    # Warm the numba JIT cache so that compile time is not counted as simulation.
    simulate(load_scenario(args.scenario, duration_s=2.0))
    stages = []
    t0 = time.perf_counter()
    last = [t0]

    def tick(msg):
        now = time.perf_counter()
        stages.append((msg, now))
        last[0] = now

    ds = simulate(scenario, progress=tick)
    t1 = time.perf_counter()
    names = [m for m, _ in stages] + ["end"]
    times = [t for _, t in stages] + [t1]
    print(f"scenario {scenario.name}: {ds.n_uavs} UAVs, {scenario.duration_s:.0f} s,"
          f" {ds.t_imu_s.size} IMU samples per UAV")
    for i in range(len(stages)):
        print(f"  {names[i]:<28s} {times[i + 1] - times[i]:7.2f} s")
    print(f"simulate total: {t1 - t0:.2f} s (target < 30 s)")
    if args.write:
        t2 = time.perf_counter()
        p = save_dataset(ds, args.write)
        print(f"write {p}: {time.perf_counter() - t2:.2f} s, {p.stat().st_size / 1e6:.0f} MB")


if __name__ == "__main__":
    main()
