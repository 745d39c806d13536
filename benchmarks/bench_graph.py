"""Time the graph estimators on the full thesis scenario (3600 s, 1 host + 9 wingmen).

Prints, per graph pipeline, the time per iSAM2 update (mean, p95), the wall time and the
real-time factor (simulated seconds per wall second), and the ratio of its time to the EKF's
measured in the same run. Targets: host-centric iSAM2 >= 100x real time, swarm >= 20x.

Usage: ``python benchmarks/bench_graph.py [--duration S] [--pipelines a,b] [--swarm NAME]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from fgnav.metrics import position_metrics
from fgnav.pipelines import RunContext, get
from fgnav.scenario import load_scenario
from fgnav.sim import simulate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenario", default="thesis_8sats")
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--pipelines", default="isam2:acauchy,isam2:flag")
    ap.add_argument("--swarm", default="swarm-sliding:acauchy,swarm-sliding:irwgh",
                    help="swarm pipelines to time ('' to skip)")
    args = ap.parse_args()
    s = load_scenario(args.scenario, duration_s=args.duration)
    simulate(load_scenario(args.scenario, duration_s=5.0))  # warm numba caches
    t0 = time.perf_counter()
    ds = simulate(s)
    print(f"simulate {s.name} {s.duration_s:.0f} s: {time.perf_counter() - t0:.1f} s")
    ctx = RunContext(ds, s.estimators)
    # Warm the EKF kernels on a tiny run so that JIT time is not counted.
    get("ekf:none").run(RunContext(simulate(load_scenario(args.scenario, duration_s=5.0)),
                                   s.estimators))
    t0 = time.perf_counter()
    _ = ctx.wingmen  # the wingmen filters, timed once
    t_wing = time.perf_counter() - t0
    ekf = get("ekf:none").run(ctx)[0]
    t_ekf_host = ekf.runtime_s
    t_ekf = t_wing + t_ekf_host
    print(f"EKF: wingmen {t_wing:.1f} s + host ekf:none {t_ekf_host:.1f} s = {t_ekf:.1f} s")
    names = [n for n in args.pipelines.split(",") if n] + [n for n in args.swarm.split(",") if n]
    for name in names:
        rows = get(name).run(ctx)
        r = rows[0]
        g = r.extras["graph"]
        wall = r.runtime_s
        swarm = name.startswith("swarm-")
        ref = t_ekf if swarm else t_ekf_host
        m = position_metrics(r.host, ds).rmse_3d_m
        print(f"{name:24s} update mean {g['update_ms_mean']:7.2f} ms  p95 {g['update_ms_p95']:7.2f}"
              f" ms  wall {wall:7.1f} s  real-time x{s.duration_s / wall:6.1f}"
              f"  time / EKF {'(wingmen+host)' if swarm else '(host)'} {wall / ref:6.2f}"
              f"  host 3D RMSE {m:.3f} m  failures {len(r.extras['failures'])}")
        if swarm:
            wm = [position_metrics(u, ds).rmse_3d_m for u in r.uavs[1:]]
            alone = [position_metrics(u, ds).rmse_3d_m for u in ctx.wingmen]
            print(f"{'':24s} wingmen 3D RMSE mean {np.mean(wm):.3f} m (own EKFs"
                  f" {np.mean(alone):.3f} m)")


if __name__ == "__main__":
    main()
