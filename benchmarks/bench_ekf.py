"""Benchmark of the thesis-baseline EKF pipelines on a full-length scenario.

Simulates the scenario once (default ``thesis_8sats``: 3600 s, 1 host + 9 wingmen, 100 Hz IMU),
then times

* the wingmen's TC filters (run once per dataset, shared by every host pipeline),
* the first cooperative host pipeline (raw ranges),
* two further host pipelines: raw ranges again and the oracle-style ranges (NaN where the true
  NLOS mask is set: a bound, labelled as such),
* the TC-only host,

and prints the seconds of each, the totals against the targets (wingmen + first host < 60 s;
each further host pipeline < 10 s on 2 cores) and the host's 3D RMSE (truth is read here, in the
benchmark, never by the estimators).

Usage::

    python benchmarks/bench_ekf.py [--scenario thesis_3sats] [--duration 3600] [--seed 1]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from fgnav import ekf
from fgnav.scenario import load_scenario
from fgnav.sim import simulate


def rmse3d(sol, ds, t_min_s: float = 0.0) -> float:
    """3D position RMSE [m] of a solution against truth at its epochs with t >= t_min_s."""
    idx = np.rint(sol.t / ds.dt_imu).astype(int)
    err = sol.ecef - ds.truth.ecef_m[sol.uav, idx]
    sel = sol.t >= t_min_s
    return float(np.sqrt((err[sel] ** 2).sum(-1).mean()))


def nees(sol, ds, t_min_s: float = 60.0) -> float:
    idx = np.rint(sol.t / ds.dt_imu).astype(int)
    err = (sol.ecef - ds.truth.ecef_m[sol.uav, idx])[sol.t >= t_min_s]
    cov = sol.cov_ecef[sol.t >= t_min_s]
    return float(np.einsum("mi,mij,mj->m", err, np.linalg.inv(cov), err).mean())


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="thesis_8sats")
    ap.add_argument("--duration", type=float, default=None, help="override duration_s [s]")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--thesis-r", action="store_true",
                    help="also run the thesis' white-wingman R inflation (wingman_error_tau_s=0)")
    args = ap.parse_args(argv)

    # Compile (or load the numba cache) on a tiny run so the timings below are steady-state.
    t0 = time.perf_counter()
    tiny = simulate(load_scenario("quick", duration_s=2.0))
    ekf.run_cooperative(tiny, ekf.run_wingmen(tiny))
    t_warm = time.perf_counter() - t0

    scn = load_scenario(args.scenario, seed=args.seed, duration_s=args.duration)
    t0 = time.perf_counter()
    ds = simulate(scn)
    t_sim = time.perf_counter() - t0
    print(f"scenario {scn.name}: {scn.duration_s:g} s, {ds.n_uavs} UAVs, host "
          f"{scn.gnss.host_visible} sats, wingmen {scn.gnss.wingman_visible}, seed {scn.seed}; "
          f"{ds.t_imu_s.size} IMU samples per UAV; {os.cpu_count()} CPUs")
    print(f"simulate: {t_sim:.1f} s   (numba warm-up/cache load: {t_warm:.1f} s)")

    oracle_ranges = np.where(ds.truth.uwb_nlos, np.nan, ds.uwb_range_m)
    rows = []

    def timed(name, fn):
        t = time.perf_counter()
        out = fn()
        dt = time.perf_counter() - t
        rows.append((name, dt, out))
        return out, dt

    wing, t_wing = timed("wingmen TC filters (9, threads)", lambda: ekf.run_wingmen(ds))
    _, t_first = timed("host cooperative, raw (first)", lambda: ekf.run_cooperative(ds, wing))
    _, t_raw2 = timed("host cooperative, raw (again)", lambda: ekf.run_cooperative(ds, wing))
    _, t_orc = timed("host cooperative, oracle mask",
                     lambda: ekf.run_cooperative(ds, wing, ranges=oracle_ranges))
    _, t_tc = timed("host TC only", lambda: ekf.run_tc(ds, 0))
    if args.thesis_r:
        cfg0 = ekf.EkfConfig(wingman_error_tau_s=0.0)
        timed("host cooperative, raw, thesis R (tau=0)",
              lambda: ekf.run_cooperative(ds, wing, cfg0))
        timed("host cooperative, oracle, thesis R (tau=0)",
              lambda: ekf.run_cooperative(ds, wing, cfg0, ranges=oracle_ranges))

    print(f"\n{'pipeline':44s} {'time [s]':>9s} {'RMSE3D [m]':>11s} {'>60 s':>8s} {'NEES':>7s}")
    for name, dt, out in rows:
        if isinstance(out, list):
            r = np.mean([rmse3d(w, ds) for w in out])
            r60 = np.mean([rmse3d(w, ds, 60.0) for w in out])
            n = np.mean([nees(w, ds) for w in out])
            print(f"{name:44s} {dt:9.2f} {r:11.3f} {r60:8.3f} {n:7.2f}  (mean over wingmen)")
        else:
            print(f"{name:44s} {dt:9.2f} {rmse3d(out, ds):11.3f} {rmse3d(out, ds, 60.0):8.3f}"
                  f" {nees(out, ds):7.2f}")
    print(f"\nwingmen + first host pipeline: {t_wing + t_first:.1f} s (target < 60 s)")
    print(f"further host pipelines: raw {t_raw2:.1f} s, oracle {t_orc:.1f} s (target < 10 s each)")
    print(f"TC-only host: {t_tc:.1f} s; all timed: {sum(r[1] for r in rows):.1f} s")


if __name__ == "__main__":
    main()
