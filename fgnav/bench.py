"""``fgnav bench`` (and ``benchmarks/run_all.py``): every benchmark on one full thesis dataset.

One dataset is simulated (default ``thesis_8sats``, 3600 s, 1 host + 9 wingmen, 100 Hz IMU) and
then timed on it:

* ``simulate``: the simulator's stages (its progress messages) and the total;
* ``pipelines``: the wingmen's shared TC filters, then every registered EKF pipeline (``tc:*``,
  ``ekf:*``) one after the other on one :class:`fgnav.pipelines.RunContext`; the wall time of each
  host pipeline excludes the shared wingmen filters (reported once, ``wingmen_ekf``);
* ``rwgh``: classic vs improved RWGH (:func:`fgnav.nlos.rwgh`, :func:`fgnav.nlos.improved_rwgh`)
  per UWB epoch, on epochs of the dataset spread evenly over the run (anchors: the wingmen's
  true positions; ranges: the measured ones, NLOS included), interleaved, the minimum of
  ``repeat`` runs per epoch kept (as ``timeit`` advises), like ``benchmarks/bench_rwgh.py``;
* ``graph``: the graph pipelines (``isam2``, ``fixedlag``, ``batch``, ``swarm-*``, whatever is
  registered) the same way -- by default each graph estimator with ``oracle`` (true NLOS
  samples dropped: the estimator's own cost, no NLOS processing) and ``irwgh`` (the thesis'
  method) -- or ``{"status": "skipped"}`` when no graph pipeline is registered.

``bench.json`` (written atomically) holds those sections, the ``ratios`` (graph / EKF wall
time for pipelines of the same NLOS handling, or against ``ekf:none`` -- the same raw ranges --
for the graphs' own handlings such as robust kernels; a joint swarm graph against that EKF
pipeline plus the wingmen's EKFs, which it replaces; the graph's ``detect``/``rwgh``/``irwgh``
pipelines reuse the ranges cleaned by the EKF pipeline of the same name, run first, so their
time excludes the NLOS processing and ``*:oracle`` gives the fair estimator-to-estimator
ratio; improved / classic RWGH per-epoch time),
``real_time_factors`` (simulated duration / wall time, > 1: faster than real time), machine
information and ``total_wall_s``. A numba warm-up on a 5 s run comes first (``warmup_s``) so
the timings are steady-state. A pipeline that raises is recorded with its error; the others run.
``bench.json`` is rewritten after every stage and pipeline with ``"complete": false`` (a long
graph benchmark that is killed loses nothing already measured), and ``true`` at the end.
"""

from __future__ import annotations

import os
import platform
import sys
import time
import traceback
from importlib.metadata import version
from pathlib import Path

import numba
import numpy as np
import scipy

from fgnav import __version__
from fgnav.jsonio import write_json
from fgnav.metrics import position_metrics
from fgnav.nlos import improved_rwgh, rwgh
from fgnav.pipelines import RunContext, catalogue, get
from fgnav.scenario import load_scenario, scenario_to_dict
from fgnav.sim import simulate

__all__ = ["machine_info", "time_rwgh", "default_pipelines", "run_bench", "format_summary",
           "bench_to_file"]

EKF_ESTIMATORS = ("tc", "ekf")
"""Estimators timed in the ``pipelines`` section; every other one is a graph benchmark."""

DEFAULT_GRAPH = ("isam2:irwgh", "isam2:acauchy", "fixedlag:acauchy", "swarm-sliding:acauchy")
"""Graph pipelines timed by default."""

# The full-history swarm solvers (swarm-isam2, swarm-batch) are left out of the default: their
# memory and update time grow with the history over the thesis hour (docs/results.md,
# "Runtime"). Time them on request with --pipelines.


def default_pipelines() -> list[str]:
    """Every EKF pipeline of the catalogue, and the graph pipelines of :data:`DEFAULT_GRAPH`."""
    cat = catalogue()
    return [n for n, s in cat.items() if s.estimator in EKF_ESTIMATORS or n in DEFAULT_GRAPH]


def machine_info() -> dict:
    """CPU count, platform and the versions the timings depend on."""
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        usable = os.cpu_count()
    info = {
        "cpu_count": os.cpu_count(),
        "cpus_usable": usable,
        "machine": platform.machine(),
        "processor": platform.processor() or None,
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "numba": numba.__version__,
        "fgnav": __version__,
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }
    info["gtsam"] = version("gtsam")
    return info


def _error(exc: BaseException) -> dict:
    return {"type": type(exc).__name__, "message": str(exc),
            "traceback": "".join(traceback.format_exception(exc))}


def time_rwgh(ds, n_epochs: int = 200, repeat: int = 3) -> dict:
    """Per-epoch wall time of classic and improved RWGH on ``n_epochs`` UWB epochs of ``ds``.

    Epochs are spread evenly over the run; anchors are the wingmen's true ECEF positions at the
    epoch, ranges the measured ones (NaN-free epochs only). Calls alternate in order (classic
    first on even epochs) and each is timed ``repeat`` times, the minimum kept.

    Returns
    -------
    dict
        Per method: ``mean_us``, ``median_us``, ``p95_us`` per epoch, ``n_solves`` (subset
        solves at the first epoch), ``median_error_m`` (3D, against the true host); and
        ``n_epochs``, ``nlos_epochs`` (epochs with at least one NLOS range), ``repeat``.
    """
    k_imu = ds.uwb_imu_index
    ok = np.flatnonzero(np.all(np.isfinite(ds.uwb_range_m), axis=0))
    picks = ok[np.unique(np.linspace(0, ok.size - 1, min(n_epochs, ok.size)).astype(int))]
    funcs = {"classic": rwgh, "improved": improved_rwgh}
    epochs = [(ds.truth.ecef_m[1:, k_imu[m]], ds.uwb_range_m[:, m], ds.truth.ecef_m[0, k_imu[m]])
              for m in picks]
    for anchors, ranges, _ in epochs[:5]:  # warm-up: imports, caches
        for f in funcs.values():
            f(anchors, ranges)
    times = {k: [] for k in funcs}
    errs = {k: [] for k in funcs}
    solves = {}
    for i, (anchors, ranges, host) in enumerate(epochs):
        order = ("classic", "improved") if i % 2 == 0 else ("improved", "classic")
        for name in order:
            best = np.inf
            for _ in range(repeat):
                t0 = time.perf_counter()
                res = funcs[name](anchors, ranges)
                best = min(best, time.perf_counter() - t0)
            times[name].append(best)
            errs[name].append(float(np.linalg.norm(res.position - host)))
            solves.setdefault(name, int(res.n_solves))
    out = {"n_epochs": len(epochs), "repeat": repeat,
           "nlos_epochs": int(np.sum(ds.truth.uwb_nlos[:, picks].any(axis=0))),
           "anchors": "true wingman positions", "prior": None}
    for name in funcs:
        us = np.asarray(times[name]) * 1e6
        out[name] = {"mean_us": float(us.mean()), "median_us": float(np.median(us)),
                     "p95_us": float(np.percentile(us, 95)), "n_solves": solves[name],
                     "median_error_m": float(np.median(errs[name]))}
    return out


def _run_pipelines(ctx, names: list[str], say, out: dict, checkpoint) -> dict:
    """Time ``names`` one after the other on ``ctx``, filling ``out`` (name -> result)."""
    duration = float(ctx.ds.t_imu_s[-1])
    for name in names:
        say(f"pipeline {name}")
        t0 = time.perf_counter()
        try:
            results = get(name).run(ctx)
        except Exception as exc:  # recorded; the other pipelines still run
            out[name] = {"status": "failed", "wall_s": time.perf_counter() - t0,
                         "error": _error(exc)}
            checkpoint()
            continue
        wall = time.perf_counter() - t0
        out[name] = {
            "status": "ok",
            "wall_s": wall,
            "real_time_factor": duration / wall if wall > 0 else None,
            "modes": {r.mode: {"runtime_s": r.runtime_s,
                               "host_rmse_3d_m": position_metrics(r.host, ctx.ds).rmse_3d_m}
                      for r in results},
        }
        checkpoint()
    return out


def run_bench(scenario, *, pipelines: list[str] | None = None, rwgh_epochs: int = 200,
              progress=None, checkpoint=None) -> dict:
    """Run every benchmark on ``scenario``; returns the ``bench.json`` document.

    Parameters
    ----------
    scenario : Scenario
    pipelines : list of str, optional
        Pipeline names to time (default :func:`default_pipelines`).
    rwgh_epochs : int
        UWB epochs for the RWGH timing.
    progress : callable(str), optional
    checkpoint : callable(dict), optional
        Called with the document so far (``"complete": False``) after every stage.
    """
    say = progress or (lambda _msg: None)
    t_total = time.perf_counter()

    def save() -> None:
        if checkpoint is not None:
            doc["total_wall_s"] = time.perf_counter() - t_total
            checkpoint(doc)

    cat = catalogue()
    names = default_pipelines() if pipelines is None else list(pipelines)
    ekf_names = [n for n in names if cat[n].estimator in EKF_ESTIMATORS]
    graph_names = [n for n in names if cat[n].estimator not in EKF_ESTIMATORS]
    duration = float(scenario.duration_s)
    doc: dict = {"format": "fgnav-bench/1", "complete": False,
                 "scenario": scenario_to_dict(scenario), "duration_s": duration,
                 "machine": machine_info(), "pipelines_requested": names}

    say("warm-up (numba JIT cache) on a 5 s run")
    t0 = time.perf_counter()
    tiny = simulate(load_scenario("quick", duration_s=5.0))
    tiny_ctx = RunContext(tiny, scenario.estimators)
    for name in names:
        try:
            cat[name].run(tiny_ctx)
        except Exception:  # a failure here shows again, recorded, in the timed run
            pass
    del tiny, tiny_ctx
    doc["warmup_s"] = time.perf_counter() - t0

    say(f"simulate {scenario.name}, {duration:g} s")
    marks: list[tuple[str, float]] = []
    t0 = time.perf_counter()
    ds = simulate(scenario, progress=lambda msg: marks.append((msg, time.perf_counter())))
    t_sim = time.perf_counter() - t0
    ends = [t for _, t in marks[1:]] + [t0 + t_sim]
    doc["simulate"] = {
        "total_s": t_sim,
        "stages_s": {msg: end - start for (msg, start), end in zip(marks, ends, strict=True)},
        "imu_samples_per_uav": int(ds.t_imu_s.size),
        "n_uavs": int(ds.n_uavs),
    }
    save()

    ctx = RunContext(ds, scenario.estimators)
    say("wingmen TC filters (shared)")
    t0 = time.perf_counter()
    ctx.wingmen  # noqa: B018 - runs the shared wingmen filters once, timed here
    doc["wingmen_ekf"] = {"wall_s": time.perf_counter() - t0, "n_wingmen": int(ds.n_wingmen)}
    doc["pipelines"] = {}
    _run_pipelines(ctx, ekf_names, say, doc["pipelines"], save)

    say(f"RWGH classic vs improved on {rwgh_epochs} epochs")
    doc["rwgh"] = time_rwgh(ds, rwgh_epochs)
    save()

    if graph_names:
        doc["graph"] = {"status": "ok", "pipelines": {}}
        _run_pipelines(ctx, graph_names, say, doc["graph"]["pipelines"], save)
    else:
        doc["graph"] = {"status": "skipped",
                        "reason": "no graph pipeline among --pipelines"}
    del ctx, ds

    doc["ratios"] = _ratios(doc)
    doc["real_time_factors"] = _real_time_factors(doc)
    doc["total_wall_s"] = time.perf_counter() - t_total
    doc["complete"] = True
    return doc


def _ratios(doc: dict) -> dict:
    r = doc["rwgh"]
    ratios = {"rwgh_improved_over_classic_median": r["improved"]["median_us"]
              / r["classic"]["median_us"],
              "rwgh_improved_over_classic_mean": r["improved"]["mean_us"]
              / r["classic"]["mean_us"]}
    graph = doc["graph"].get("pipelines", {})
    ekf = doc["pipelines"]
    over = {}
    for name, g in graph.items():
        estimator, nlos = name.split(":", 1)
        # The EKF pipeline of the same NLOS handling, or the raw-range one for the graphs'
        # own handlings (kernels, flag, gnc): the same input data.
        ref = f"ekf:{nlos}" if f"ekf:{nlos}" in ekf else "ekf:none"
        e = ekf.get(ref)
        if g.get("status") != "ok" or not e or e.get("status") != "ok":
            continue
        if estimator.startswith("swarm-"):  # the swarm graph replaces the wingmen's EKFs too
            over[f"{name} / ({ref} + wingmen EKFs)"] = g["wall_s"] / (
                e["wall_s"] + doc["wingmen_ekf"]["wall_s"])
        else:
            over[f"{name} / {ref}"] = g["wall_s"] / e["wall_s"]
    ratios["graph_over_ekf_wall"] = over if over else None
    return ratios


def _real_time_factors(doc: dict) -> dict:
    d = doc["duration_s"]
    rtf = {"simulate": d / doc["simulate"]["total_s"], "wingmen_ekf": d / doc["wingmen_ekf"]
           ["wall_s"]}
    for section in (doc["pipelines"], doc["graph"].get("pipelines", {})):
        for name, p in section.items():
            if p.get("status") == "ok":
                rtf[name] = p["real_time_factor"]
    if doc["pipelines"].get("ekf:none", {}).get("status") == "ok":
        rtf["ekf:none incl. wingmen"] = d / (doc["pipelines"]["ekf:none"]["wall_s"]
                                             + doc["wingmen_ekf"]["wall_s"])
    return rtf


def format_summary(doc: dict) -> str:
    """A plain-text summary of a ``bench.json`` document."""
    m = doc["machine"]
    lines = [
        f"fgnav bench: {doc['scenario']['name']}, {doc['duration_s']:g} s simulated,"
        f" {doc['simulate']['n_uavs']} UAVs; {m['cpus_usable']} usable CPUs, Python"
        f" {m['python']}, numpy {m['numpy']}",
        f"  warm-up (not counted below)         {doc['warmup_s']:8.1f} s",
        f"  simulate                            {doc['simulate']['total_s']:8.1f} s",
    ]
    for stage, t in doc["simulate"]["stages_s"].items():
        lines.append(f"    {stage:34s}{t:8.2f} s")
    lines.append(f"  wingmen TC filters (shared)         {doc['wingmen_ekf']['wall_s']:8.1f} s")
    sections = [doc["pipelines"], doc["graph"].get("pipelines", {})]
    for sec in sections:
        for name, p in sec.items():
            if p["status"] == "ok":
                rmse = ", ".join(f"{mode} {v['host_rmse_3d_m']:.3f} m"
                                 for mode, v in p["modes"].items())
                lines.append(f"  {name:36s}{p['wall_s']:8.1f} s   x{p['real_time_factor']:7.1f}"
                             f" real time   host 3D RMSE {rmse}")
            else:
                lines.append(f"  {name:36s}  FAILED {p['error']['type']}:"
                             f" {p['error']['message']}")
    if doc["graph"]["status"] == "skipped":
        lines.append(f"  graph benchmarks skipped: {doc['graph']['reason']}")
    r = doc["rwgh"]
    lines.append(f"  RWGH per epoch ({r['n_epochs']} epochs, {r['nlos_epochs']} with NLOS,"
                 f" min of {r['repeat']}):")
    for name in ("classic", "improved"):
        x = r[name]
        lines.append(f"    {name:9s} {x['n_solves']:4d} solves  median {x['median_us']:8.0f} us"
                     f"  mean {x['mean_us']:8.0f} us  p95 {x['p95_us']:8.0f} us")
    ra = doc["ratios"]
    lines.append(f"  improved / classic RWGH: {ra['rwgh_improved_over_classic_median']:.3f}"
                 " (medians)")
    if ra["graph_over_ekf_wall"]:
        for k, v in ra["graph_over_ekf_wall"].items():
            lines.append(f"  {k}: {v:.2f}")
    lines.append(f"  total wall time {doc['total_wall_s']:.1f} s")
    return "\n".join(lines)


def bench_to_file(scenario, out: Path, *, pipelines: list[str] | None = None,
                  rwgh_epochs: int = 200, progress=None) -> dict:
    """Run :func:`run_bench` and write ``bench.json`` to ``out`` (atomically, after every
    stage, so an interrupted run keeps what it measured); returns the document."""
    out = Path(out)

    def write(doc: dict) -> None:
        write_json(out, doc)

    doc = run_bench(scenario, pipelines=pipelines, rwgh_epochs=rwgh_epochs, progress=progress,
                    checkpoint=write)
    write(doc)
    return doc
