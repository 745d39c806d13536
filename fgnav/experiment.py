"""``fgnav run`` as a library function: simulate (or take) a dataset, run pipelines on it, score
them where truth exists, and write the run folder (``report.json``, ``report.md``, figures).

:func:`run_pipelines` runs named pipelines on one dataset (a failing pipeline becomes a failed
row, the others go on); :func:`build_report` turns their results into the ``report.json``
document (schema: ``docs/pipelines.md``); :func:`run` does the whole job for the CLI.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from fgnav import __version__
from fgnav.config import EstimatorConfig
from fgnav.ekf import run_cooperative
from fgnav.errors import ConfigError
from fgnav.health import dataset_warnings, solution_health
from fgnav.measurements import Dataset
from fgnav.metrics import DEFAULT_WARMUP_S, nlos_scores, position_metrics, relative_metrics
from fgnav.nlos.processors import Rwgh
from fgnav.outputs import RunFolder
from fgnav.pipelines import PipelineResult, RunContext, get
from fgnav.pipelines.checks import RunShape
from fgnav.plots import write_figures
from fgnav.report import render_markdown, write_report
from fgnav.scenario import Scenario, scenario_to_dict
from fgnav.solution import Solution

__all__ = ["run", "run_pipelines", "build_report", "describe_dataset", "exponent_sweep",
           "RunOutcome", "check_warmup", "shape_of_dataset", "shape_of_scenario",
           "default_out_dir", "RUN_OUTPUTS"]


def describe_dataset(ds: Dataset) -> str:
    """A short human-readable summary of a dataset."""
    vis = np.isfinite(ds.gnss_pr_m).sum(-1)
    s = ds.scenario
    head = (f"scenario {s.name!r} seed {s.seed}: " if s is not None else "recorded dataset: ")
    lines = [
        head + f"{ds.n_uavs} UAVs (1 host + {ds.n_wingmen} wingmen),"
        f" {ds.t_imu_s[-1] - ds.t_imu_s[0]:.0f} s",
        f"  IMU   {ds.t_imu_s.size} samples per UAV at {1 / ds.dt_imu:.0f} Hz",
        f"  GNSS  {ds.t_gnss_s.size} epochs, {ds.gnss_sat_ecef_m.shape[1]} satellites;"
        f" visible host {vis[0].min()}-{vis[0].max()},"
        f" wingmen {vis[1:].min() if ds.n_wingmen else 0}-{vis[1:].max() if ds.n_wingmen else 0}",
    ]
    if ds.truth is None:
        lines.append(f"  UWB   {ds.t_uwb_s.size} epochs x {ds.n_wingmen} links; no truth given")
        return "\n".join(lines)
    tr = ds.truth
    speed = np.linalg.norm(tr.vel_enu_mps[0], axis=-1)
    lines += [
        f"  UWB   {ds.t_uwb_s.size} epochs x {ds.n_wingmen} links;"
        f" NLOS {100 * tr.uwb_nlos.mean():.1f} % of samples,"
        f" at most {tr.uwb_nlos.sum(0).max()} links at once",
        f"  range host-wingman {tr.range_m.min():.0f}-{tr.range_m.max():.0f} m,"
        f" host height {tr.lla[0, :, 2].min():.0f}-{tr.lla[0, :, 2].max():.0f} m,"
        f" host speed {speed.min():.0f}-{speed.max():.0f} m/s",
    ]
    return "\n".join(lines)


def shape_of_dataset(ds: Dataset) -> RunShape:
    """The :class:`~fgnav.pipelines.checks.RunShape` of a dataset."""
    return RunShape(n_wingmen=ds.n_wingmen, imu_rate_hz=ds.spec.imu_rate_hz,
                    gnss_rate_hz=ds.gnss_rate_hz, uwb_rate_hz=ds.uwb_rate_hz)


def shape_of_scenario(s: Scenario) -> RunShape:
    """The :class:`~fgnav.pipelines.checks.RunShape` of the dataset ``s`` will simulate."""
    return RunShape(n_wingmen=s.swarm.wingmen, imu_rate_hz=s.imu.rate_hz,
                    gnss_rate_hz=s.gnss.rate_hz, uwb_rate_hz=s.uwb.rate_hz)


RUN_OUTPUTS = ("report.json", "report.md", "*.png")
"""Files ``fgnav run`` writes into its folder (a previous run's are removed first)."""


def check_warmup(duration_s: float, key: str, warmup_s: float = DEFAULT_WARMUP_S) -> None:
    """Refuse a run with no epoch after the warm-up, before anything is computed."""
    if duration_s <= warmup_s:
        raise ConfigError(key, f"the run ({duration_s:g} s) must be longer than the"
                          f" {warmup_s:g} s warm-up after which errors are scored")


def run_pipelines(ctx: RunContext, names: list[str], *, progress: bool = False
                  ) -> tuple[list[PipelineResult], list[dict]]:
    """Run pipelines ``names`` on ``ctx.ds`` in order.

    Returns
    -------
    results : list of PipelineResult
        One per pipeline and mode that finished.
    failures : list of dict
        ``{"name", "status": "failed", "error", "type", "message", "traceback"}`` for each
        pipeline that raised (``error``: one line); the others still ran.
    """
    results: list[PipelineResult] = []
    failures: list[dict] = []
    bar = tqdm(total=len(names), desc="pipelines", unit="pipeline", disable=not progress,
               file=sys.stderr, leave=False)
    try:
        for name in names:
            bar.set_postfix_str(name)
            try:
                results.extend(get(name).run(ctx))
            except Exception as exc:  # one pipeline's failure keeps every other result
                failures.append({"name": name, "status": "failed",
                                 "error": f"{type(exc).__name__}: {exc}",
                                 "type": type(exc).__name__, "message": str(exc),
                                 "traceback": "".join(traceback.format_exception(exc))})
            bar.update()
    finally:
        bar.close()
    return results, failures


def _solution_stats(sol: Solution) -> dict:
    """Truth-free summary of a solution: epochs and the position 1-sigma it claims."""
    sd = np.sqrt(np.clip(np.trace(sol.cov_ecef, axis1=1, axis2=2), 0.0, None))
    ok = np.isfinite(sd)
    return {"n_epochs": int(sol.t.size),
            "pos_sd_3d_m_mean": float(np.mean(sd[ok])) if ok.any() else None,
            "pos_sd_3d_m_max": float(np.max(sd[ok])) if ok.any() else None}


def _wingmen_of(r: PipelineResult, shared: list[Solution] | None) -> list[Solution] | None:
    """The wingman solutions a row stands for: its own (swarm graphs, EKF rows), else the
    shared EKF solutions the pipeline used (host-centric graphs); None for ``tc``."""
    own = [s for s in (r.uavs or []) if s.uav > 0]
    if own:
        return own
    if r.estimator == "tc" or shared is None:
        return None
    return shared


def _row(ds: Dataset, r: PipelineResult, warmup_s: float,
         shared: list[Solution] | None = None) -> dict:
    score = (lambda s: position_metrics(s, ds, warmup_s).as_dict()) if ds.truth is not None \
        else _solution_stats
    row = {"name": r.name, "estimator": r.estimator, "nlos": r.nlos, "mode": r.mode,
           "status": "ok", "reads_truth": r.reads_truth, "host": score(r.host),
           "runtime_s": r.runtime_s}
    if r.uavs is not None:
        row["uavs"] = [dict(uav=s.uav, **score(s)) for s in r.uavs]
    row.update(r.extras)
    if r.record is not None:
        if ds.truth is not None:
            row.update(nlos_scores(ds, r.record))
        if r.record.rejected is not None:
            row["rwgh_epochs_rejected"] = int(r.record.rejected.sum())
    if r.host.info.get("failures"):
        row["failures"] = r.host.info["failures"]
    wingmen = _wingmen_of(r, shared)
    row["health"] = solution_health(ds, r.host, [r.host, *(wingmen or [])])
    if ds.truth is not None and wingmen:
        row.update(relative_metrics(r.host, wingmen, ds, warmup_s))
    return row


def _config_json(d):
    """A configuration as JSON values: non-finite numbers as strings ("inf"), so that a report
    states the setting it ran with (JSON has no inf)."""
    if isinstance(d, dict):
        return {k: _config_json(v) for k, v in d.items()}
    if isinstance(d, list):
        return [_config_json(v) for v in d]
    if isinstance(d, float) and not np.isfinite(d):
        return str(d)
    return d


def _scenario_json(s: Scenario | None, config: EstimatorConfig) -> dict | None:
    """The resolved scenario, its estimator sections replaced by the ones the run used."""
    if s is None:
        return None
    d = scenario_to_dict(s)
    d.update(dataclasses.asdict(config))
    return _config_json(d)


def build_report(ds: Dataset, results: list[PipelineResult], ctx: RunContext, *,
                 failures: list[dict] | None = None, warmup_s: float = DEFAULT_WARMUP_S
                 ) -> dict:
    """The ``report.json`` document (schema: ``docs/pipelines.md``)."""
    s = ds.scenario
    truth = ds.truth is not None
    shared = ctx.wingmen if ctx.wingmen_ready else None
    rows = [_row(ds, r, warmup_s, shared) for r in results]
    warnings = dataset_warnings(ds)
    warnings += [f"{r['name']} ({r['mode']}): {w}" for r in rows for w in r["health"]["warnings"]]
    warnings += [f"{f['name']}: failed: {f['error']}" for f in failures or []]
    return {
        "fgnav_version": __version__,
        "scenario": _scenario_json(s, ctx.config),
        "estimators": _config_json(dataclasses.asdict(ctx.config)),
        "seed": s.seed if s is not None else None,
        "duration_s": float(ds.t_imu_s[-1] - ds.t_imu_s[0]),
        "warmup_s": warmup_s,
        "truth": truth,
        "evaluation": ("host position at the GNSS epochs after the warm-up; ENU axes at the"
                       " origin" if truth else "no truth was given: solutions are not scored;"
                       " rows give the epochs and the position sigma each solution claims"),
        "shared": {"wingmen_ekf_runtime_s": ctx.wingmen_runtime_s},
        "warnings": warnings,
        "pipelines": rows + list(failures or []),
    }


def exponent_sweep(ctx: RunContext, exponents=(2, 4, 6, 8, 10), *,
                   warmup_s: float = DEFAULT_WARMUP_S) -> list[dict]:
    """Thesis Table 6.1: ``ekf:irwgh`` host RMSE for each weight exponent p (same dataset)."""
    ds = ctx.ds
    rows = []
    for p in exponents:
        t0 = time.perf_counter()
        cfg = dataclasses.replace(ctx.config.nlos, rwgh_exponent=float(p))
        proc = Rwgh(ds, True, cfg, ctx.uwb_sigma_m)
        host = run_cooperative(ds, ctx.wingmen, ctx.config.ekf, proc)
        m = position_metrics(host, ds, warmup_s).as_dict()
        rows.append({"exponent": p, "rmse_3d_m": m["rmse_3d_m"], "rmse_ecef_m": m["rmse_ecef_m"],
                     "runtime_s": time.perf_counter() - t0})
    return rows


@dataclass(frozen=True)
class RunOutcome:
    """What :func:`run` produced: the report, its folder and the exit status (1: some
    pipeline failed)."""

    report: dict
    markdown: str
    out_dir: Path
    status: int


def default_out_dir(ds_or_scenario) -> Path:
    """``results/<scenario>-<seed>-<timestamp>`` (``results/run-<timestamp>`` without one)."""
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    s = ds_or_scenario if isinstance(ds_or_scenario, Scenario) else ds_or_scenario.scenario
    return Path("results") / (f"{s.name}-{s.seed}-{stamp}" if s is not None else f"run-{stamp}")


def run(ds: Dataset, names: list[str], config: EstimatorConfig, *, out: Path | None = None,
        exponent_sweep_table: bool = False, figures: bool = True, progress: bool = False,
        say=None) -> RunOutcome:
    """Run ``names`` on ``ds`` with ``config`` and write the run folder.

    Parameters
    ----------
    ds : Dataset
        Simulated or recorded measurements (truth optional).
    names : list of str
        Pipeline names (:func:`fgnav.pipelines.resolve_names`).
    config : EstimatorConfig
        The estimators' sections.
    out : Path, optional
        Run folder; default ``results/<scenario>-<seed>-<timestamp>``.
    exponent_sweep_table : bool
        Also run the thesis Table 6.1 exponent sweep (needs truth).
    figures : bool
        Write the PNG figures.
    """
    out = Path(out) if out is not None else default_out_dir(ds)
    if exponent_sweep_table:
        ds.require_truth("the exponent sweep")
    summary = describe_dataset(ds)
    # The folder is held from before the first pipeline to the last file written.
    with RunFolder(out, "--out", RUN_OUTPUTS):
        t0 = time.perf_counter()
        ctx = RunContext(ds, config)
        results, failures = run_pipelines(ctx, names, progress=progress)
        report = build_report(ds, results, ctx, failures=failures)
        if exponent_sweep_table:
            if say:
                say("exponent sweep (thesis Table 6.1)")
            report["exponent_sweep"] = exponent_sweep(ctx)
        report["total_runtime_s"] = time.perf_counter() - t0
        md = render_markdown(report, summary)
        write_report(out, report, md)
        if figures:
            write_figures(out, ds, results, DEFAULT_WARMUP_S)
    return RunOutcome(report=report, markdown=md, out_dir=out, status=1 if failures else 0)
