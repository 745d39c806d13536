"""Cholesky against QR in the graph's iSAM2 (``graph.factorization``) on the same flight.

Runs one graph pipeline twice on the same simulated flight (scenario and seed), once per
factorisation, each in its own process that simulates the flight itself; the two start
together, so both share the machine alike (use two free cores). Prints per factorisation the
pipeline's wall time, the time per iSAM2 update (mean, p95), the failures recovered, the
host's causal 3D RMSE and position NEES, and the process' peak resident memory in GiB (the
whole process: dataset and wingmen filters included); then the ratios QR / Cholesky,
measured in this one run.

The default is the configuration whose hours hit indeterminate systems: realistic GNSS
errors, pseudorange-error states on in the EKFs and in the graph.

Usage: ``python benchmarks/bench_factorization.py [--scenario S] [--seed N] [--duration S]
[--pipeline P] [--set KEY=VALUE ...]``.
"""

from __future__ import annotations

import argparse
import resource
from concurrent.futures import ProcessPoolExecutor

from fgnav.errors import FgnavError
from fgnav.metrics import position_metrics
from fgnav.pipelines import GRAPH_ESTIMATORS, RunContext, get
from fgnav.scenario import load_scenario
from fgnav.sim import simulate

REALISTIC = ["gnss.error_model=realistic", "ekf.gnss_error_states=true",
             "graph.gnss_error_states=true"]


def _run(scenario: str, overrides: list[str], seed: int, duration: float | None,
         pipeline: str, factorization: str) -> dict:
    s = load_scenario(scenario, overrides + [f"graph.factorization={factorization}"],
                      seed=seed, duration_s=duration)
    ds = simulate(s)
    ctx = RunContext(ds, s.estimators)
    _ = ctx.wingmen  # the wingmen's filters are not part of the timed pipeline
    rows = [r for r in get(pipeline).run(ctx) if r.mode == "causal"]
    r = rows[0]
    m = position_metrics(r.host, ds)
    g = r.extras["graph"]
    return {"wall_s": r.runtime_s, "update_ms_mean": g["update_ms_mean"],
            "update_ms_p95": g["update_ms_p95"], "failures": len(r.extras["failures"]),
            "rmse_3d_m": m.rmse_3d_m, "nees": m.nees_pos_mean,
            "peak_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}  # KiB on Linux


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="thesis_1sat")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--duration", type=float, default=None, help="seconds (default: scenario's)")
    ap.add_argument("--pipeline", default="isam2:detect")
    ap.add_argument("--set", dest="overrides", action="append", default=None,
                    metavar="KEY=VALUE", help="scenario overrides (default: realistic errors"
                    " with error states on in both estimators)")
    args = ap.parse_args()
    overrides = REALISTIC if args.overrides is None else args.overrides
    try:
        spec = get(args.pipeline)
    except FgnavError as exc:
        raise SystemExit(f"bench_factorization: {exc}") from None
    if spec.estimator not in GRAPH_ESTIMATORS:
        raise SystemExit(f"bench_factorization: {args.pipeline!r} is not a graph pipeline"
                         f" (estimators: {', '.join(GRAPH_ESTIMATORS)})")
    names = ("CHOLESKY", "QR")
    with ProcessPoolExecutor(max_workers=2, max_tasks_per_child=1) as pool:
        futs = [pool.submit(_run, args.scenario, overrides, args.seed, args.duration,
                            args.pipeline, f) for f in names]
        try:
            res = dict(zip(names, (f.result() for f in futs), strict=True))
        except (FgnavError, ValueError) as exc:
            raise SystemExit(f"bench_factorization: {exc}") from None
    print(f"{args.pipeline} on {args.scenario} seed {args.seed}, {' '.join(overrides)}")
    for f, r in res.items():
        print(f"{f:8s} wall {r['wall_s']:7.1f} s  update mean {r['update_ms_mean']:7.2f} ms"
              f"  p95 {r['update_ms_p95']:7.2f} ms  failures {r['failures']}"
              f"  3D RMSE {r['rmse_3d_m']:.3f} m  NEES {r['nees']:.2f}"
              f"  peak {r['peak_gib']:.1f} GiB")
    c, q = res["CHOLESKY"], res["QR"]
    print(f"QR / Cholesky: wall {q['wall_s'] / c['wall_s']:.2f}  update mean"
          f" {q['update_ms_mean'] / c['update_ms_mean']:.2f}  peak memory"
          f" {q['peak_gib'] / c['peak_gib']:.2f}")


if __name__ == "__main__":
    main()
