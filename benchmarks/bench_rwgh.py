"""Time and score classic vs improved RWGH (fgnav.nlos.residual_weighting) on random epochs.

Usage: ``python benchmarks/bench_rwgh.py [--epochs 200] [--seed 0]``. Targets at n = 9, one core:
improved RWGH <= 300 us and classic <= 600 us per epoch (median). Measured on the 2-core machine
with the numba kernels (two runs): improved 172-174 us, classic 372-379 us, ratio 2.2; the
batched numpy solver they replaced took 2.0 ms and 3.5 ms. Prints

* wall time per epoch [us] of classic and improved RWGH, measured interleaved in the same run
  (each epoch timed ``--repeat`` times, the minimum kept, as ``timeit`` advises), and their ratio;
* accuracy over the epochs, 3 of 9 ranges biased by U(40, 60) m, UWB noise 0.15 m: 3D error
  RMSE, median, 95th percentile and the fraction of epochs off by more than 3 m, for
  ``min_subset`` 3 / 4 / 5, weight exponents 1-10, ``max_gdop`` 5 / 10 / 30, and with and
  without an INS-like prior (N(host, 3^2 m^2), ``prior_sigma`` = 6 m) for the prior gate.

Errors are against the true host position. Geometry: wingmen 30-200 m from the host, azimuths
random, elevations alternating in sign with magnitude 10-45 deg (the scenario default
``swarm.elevation_deg``), GDOP at the host <= 5.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from fgnav.nlos.residual_weighting import improved_rwgh, rwgh
from fgnav.nlos.trilateration import gdop, trilaterate

UWB_SD_M = 0.15
TARGET_US = {"improved": 300.0, "classic": 600.0}  # per epoch, median, n = 9
THESIS_TABLE_6_1_RMSE_M = {2: 2.56, 4: 2.01, 6: 1.62, 8: 1.47, 10: 1.45}


def formation(rng: np.random.Generator, host_n: np.ndarray, n: int) -> np.ndarray:
    """Anchors (n, 3) [m] around ``host_n``; redrawn until GDOP <= 5 at the host."""
    while True:
        az_rad = rng.uniform(0.0, 2.0 * np.pi, n)
        el_rad = np.radians(rng.uniform(10.0, 45.0, n)) * np.where(np.arange(n) % 2, 1.0, -1.0)
        r_m = rng.uniform(30.0, 200.0, n)
        u = np.stack(
            [np.cos(el_rad) * np.cos(az_rad), np.cos(el_rad) * np.sin(az_rad), np.sin(el_rad)],
            axis=-1,
        )
        anchors_n = host_n + r_m[:, None] * u
        if gdop(anchors_n, host_n) <= 5.0:
            return anchors_n


def make_epochs(n_epochs: int, seed: int, n: int = 9, n_nlos: int = 3):
    """Seeded epochs: (host (3,), anchors (n, 3), ranges (n,), prior (3,)), all in metres."""
    epochs = []
    for ss in np.random.SeedSequence(seed).spawn(n_epochs):
        rng = np.random.default_rng(ss)
        host_n = rng.uniform(-100.0, 100.0, 3)
        anchors_n = formation(rng, host_n, n)
        ranges_m = np.linalg.norm(anchors_n - host_n, axis=1) + rng.normal(0.0, UWB_SD_M, n)
        nlos = rng.choice(n, n_nlos, replace=False)
        ranges_m[nlos] += rng.uniform(40.0, 60.0, n_nlos)
        prior_n = host_n + rng.normal(0.0, 3.0, 3)
        epochs.append((host_n, anchors_n, ranges_m, prior_n))
    return epochs


def time_epochs(epochs, repeat: int):
    """Per-epoch wall times [s] (min of ``repeat``) of classic and improved, interleaved."""
    t = {"classic": [], "improved": []}
    funcs = {"classic": rwgh, "improved": improved_rwgh}
    for i, (_, anchors, ranges, _) in enumerate(epochs):
        order = ("classic", "improved") if i % 2 == 0 else ("improved", "classic")
        for name in order:
            best = np.inf
            for _ in range(repeat):
                t0 = time.perf_counter()
                funcs[name](anchors, ranges)
                best = min(best, time.perf_counter() - t0)
            t[name].append(best)
    return {k: np.array(v) for k, v in t.items()}


def errors(epochs, fn, use_prior=False, **kwargs):
    """3D errors [m] of ``fn`` over the epochs, and how many results were flagged fallbacks."""
    err, n_fallback = [], 0
    for host, anchors, ranges, prior in epochs:
        if use_prior:
            res = fn(anchors, ranges, prior, 6.0, **kwargs)
        else:
            res = fn(anchors, ranges, **kwargs)
        n_fallback += res.fallback is not None
        err.append(np.linalg.norm(res.position - host))
    return np.array(err), n_fallback


def summary(err: np.ndarray) -> str:
    rmse = np.sqrt(np.mean(err**2))
    return (
        f"RMSE {rmse:8.3f}  median {np.median(err):6.3f}  p95 {np.percentile(err, 95):7.3f}"
        f"  >3 m {100.0 * np.mean(err > 3.0):5.1f} %"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--epochs", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3, help="timing repeats per epoch (min kept)")
    args = ap.parse_args()
    t_start = time.perf_counter()
    epochs = make_epochs(args.epochs, args.seed)

    # ---- speed ------------------------------------------------------------------------------
    time_epochs(epochs[:10], 1)  # warm-up (imports, caches)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    t = time_epochs(epochs, args.repeat)
    print(
        f"RWGH timing: n = 9 wingmen, {args.epochs} epochs, min of {args.repeat} runs each, "
        f"interleaved; 1-min load average {load:.2f} on {os.cpu_count()} cores"
    )
    n_solves = {
        "classic": rwgh(epochs[0][1], epochs[0][2]).n_solves,
        "improved": improved_rwgh(epochs[0][1], epochs[0][2]).n_solves,
    }
    for name in ("classic", "improved"):
        us = t[name] * 1e6
        print(
            f"  {name:8s} ({n_solves[name]:3d} subset solves): mean {us.mean():7.0f} us, "
            f"median {np.median(us):7.0f} us, p95 {np.percentile(us, 95):7.0f} us per epoch"
        )
    ratio_mean = t["classic"].mean() / t["improved"].mean()
    ratio_median = np.median(t["classic"]) / np.median(t["improved"])
    met = {name: np.median(t[name]) <= TARGET_US[name] * 1e-6 for name in TARGET_US}
    print(
        f"  classic / improved: {ratio_mean:.2f} (means), {ratio_median:.2f} (medians); targets "
        + ", ".join(
            f"{name} <= {TARGET_US[name]:.0f} us: {'met' if met[name] else 'NOT met'}"
            for name in TARGET_US
        )
        + " (median)"
    )

    # ---- accuracy ---------------------------------------------------------------------------
    print(
        f"\nAccuracy: 3 of 9 ranges biased by U(40, 60) m, noise {UWB_SD_M} m, "
        f"{args.epochs} epochs; 3D error against the true host [m]"
    )
    ls_err = np.array([np.linalg.norm(trilaterate(a, d)[0] - h) for h, a, d, _ in epochs])
    print(f"  {'least squares, all ranges':44s} {summary(ls_err)}")
    for use_prior in (False, True):
        tag = "prior N(host, 3^2), sigma 6 m" if use_prior else "no prior"
        print(f"  -- min_subset ({tag}):")
        for s in (3, 4, 5):
            for name, fn in (("improved", improved_rwgh), ("classic", rwgh)):
                err, nfb = errors(epochs, fn, use_prior, min_subset=s)
                label = f"{name}, min_subset={s}" + (" (default)" if s == 4 else "")
                fb = f"  fallbacks {nfb}" if nfb else ""
                print(f"  {label:44s} {summary(err)}{fb}")
    for use_prior in (False, True):
        tag = "prior, sigma 6 m" if use_prior else "no prior"
        print(
            f"  -- improved RWGH weight exponent, min_subset=4 ({tag}; thesis Table 6.1, "
            "its own scenario, in brackets):"
        )
        for p in (1, 2, 4, 6, 8, 10):
            err, _ = errors(epochs, improved_rwgh, use_prior, exponent=p)
            ref = f"[{THESIS_TABLE_6_1_RMSE_M[p]:.2f}]" if p in THESIS_TABLE_6_1_RMSE_M else "[-]"
            print(f"  {f'exponent {p:2d} {ref}':44s} {summary(err)}")
    print("  -- max_gdop (improved, min_subset=4, no prior):")
    for g in (5.0, 10.0, 30.0):
        err, _ = errors(epochs, improved_rwgh, False, max_gdop=g)
        label = f"max_gdop {g:g}" + (" (default)" if g == 10.0 else "")
        print(f"  {label:44s} {summary(err)}")
    print(f"\ntotal benchmark time {time.perf_counter() - t_start:.1f} s")


if __name__ == "__main__":
    main()
