"""``fgnav run``: simulate (or load) a dataset, run the pipelines on it, print the thesis-style
tables and write the run folder (``report.json``, ``report.md``)."""

from __future__ import annotations

import datetime as _dt
import sys
import time
from pathlib import Path

from fgnav.cli import _load, _stderr_progress, describe_dataset

__all__ = ["main_run", "run_experiment", "build_report"]


def _progress_bar(names, enabled):
    from tqdm import tqdm

    return tqdm(total=len(names), desc="pipelines", unit="pipeline", disable=not enabled,
                file=sys.stderr, leave=False)


def run_experiment(ds, names, *, progress=False, warmup_s=None, ekf_cfg=None):
    """Run pipelines ``names`` on dataset ``ds``; returns (results, context)."""
    from fgnav.metrics import DEFAULT_WARMUP_S
    from fgnav.pipelines import RunContext, get

    ctx = RunContext(ds, DEFAULT_WARMUP_S if warmup_s is None else warmup_s, ekf_cfg)
    results = []
    bar = _progress_bar(names, progress)
    try:
        for name in names:
            bar.set_postfix_str(name)
            results.extend(get(name).run(ctx))
            bar.update()
    finally:
        bar.close()
    return results, ctx


def _row(ctx, r) -> dict:
    row = {
        "name": r.name,
        "estimator": r.estimator,
        "nlos": r.nlos,
        "mode": r.mode,
        "reads_truth": r.reads_truth,
        "host": ctx.metrics(r.host),
        "runtime_s": r.runtime_s,
    }
    if r.uavs is not None:
        row["uavs"] = [dict(uav=s.uav, **ctx.metrics(s)) for s in r.uavs]
    row.update(r.extras)
    if r.host.info.get("failures"):
        row["failures"] = r.host.info["failures"]
    return row


def build_report(ds, results, ctx) -> dict:
    """The ``report.json`` document (schema: README, "report.json")."""
    from fgnav import __version__
    from fgnav.scenario import scenario_to_dict

    return {
        "fgnav_version": __version__,
        "scenario": scenario_to_dict(ds.scenario),
        "seed": ds.scenario.seed,
        "duration_s": ds.scenario.duration_s,
        "warmup_s": ctx.warmup_s,
        "evaluation": "host position at the GNSS epochs after the warm-up; truth from the"
        " simulator; ENU axes at the scenario origin",
        "shared": {"wingmen_ekf_runtime_s": ctx.wingmen_runtime_s},
        "pipelines": [_row(ctx, r) for r in results],
    }


def thesis_style_tables(report: dict) -> list[str]:
    """Tables 7.x (ekf:none -> ekf:detect) and 8.x (ekf:none -> ekf:irwgh) when both ran."""
    from fgnav.report import format_thesis_table

    rows = {p["name"]: p for p in report["pipelines"] if p["mode"] == "causal"}
    n_sat = report["scenario"]["gnss"]["host_visible"]
    out = []
    for method in ("detect", "irwgh"):
        a, b = rows.get("ekf:none"), rows.get(f"ekf:{method}")
        if a and b:
            out.append(format_thesis_table(a["host"], b["host"], method, n_sat, "ekf:none",
                                           f"ekf:{method}"))
    return out


def render_markdown(report: dict, dataset_summary: str) -> str:
    from fgnav.report import format_pipeline_table, format_uav_table

    lines = [
        f"# fgnav run: {report['scenario']['name']} (seed {report['seed']})",
        "",
        "```",
        dataset_summary,
        "```",
        "",
        f"Host position errors at the GNSS epochs after a {report['warmup_s']:.0f} s warm-up;"
        " x/y/z are ECEF axes (the thesis' axes), E/N/U the local level at the origin."
        " NEES: mean position NEES (3 DoF, consistent = 3). Pipelines marked (bound) read the"
        " true NLOS mask.",
        "",
    ]
    for t in thesis_style_tables(report):
        lines += [t, ""]
    lines += ["## All pipelines", "", format_pipeline_table(report["pipelines"]), ""]
    uav_table = format_uav_table(report["pipelines"])
    if uav_table:
        lines += ["## Every UAV (joint swarm graphs)", "",
                  "3D RMSE (m) of each UAV's own solution, same epochs as above.", "",
                  uav_table, ""]
    if "exponent_sweep" in report:
        from fgnav.report import thesis_tables

        thesis = thesis_tables()["table_6_1"]
        ref = dict(zip(thesis["exponent"], thesis["rmse_m"], strict=True))
        lines += ["## Improved RWGH weight exponent (thesis Table 6.1)", "",
                  "| exponent p | host 3D RMSE (m) | thesis RMSE (m) |", "|---|---|---|"]
        for r in report["exponent_sweep"]:
            th = ref.get(r["exponent"])
            lines.append(f"| {r['exponent']} | {r['rmse_3d_m']:.4f} |"
                         f" {'-' if th is None else f'{th:.2f}'} |")
        lines += ["", "The thesis does not say which RMSE its Table 6.1 is (3D or one axis);"
                  " ours is the host's 3D RMSE.", ""]
    det = [(p["name"], p["nlos_detection"]) for p in report["pipelines"] if "nlos_detection" in p]
    if det:
        lines += ["## NLOS detection (per sample, against the true mask)", "",
                  "| pipeline | precision | recall | mean delay (s) | missed events |",
                  "|---|---|---|---|---|"]
        for name, d in det:
            lines.append(f"| {name} | {d['precision']:.3f} | {d['recall']:.3f} |"
                         f" {d['mean_delay_s']:.2f} | {d['missed_events']}/{d['n_events']} |")
        lines += ["", "Distances fed to the filter, RMSE against the TRUE distance (m):", "",
                  "| pipeline | wingman 1 | wingman 5 | wingman 9 | all | NLOS samples |",
                  "|---|---|---|---|---|---|"]
        for p in report["pipelines"]:
            d = p.get("distance_rmse_m")
            if d:
                w = d["thesis_wingmen_1_5_9"]
                f = lambda x: "-" if x is None else f"{x:.3f}"  # noqa: E731
                lines.append(f"| {p['name']} | {f(w.get('1'))} | {f(w.get('5'))} |"
                             f" {f(w.get('9'))} | {f(d['all'])} | {f(d['nlos_samples'])} |")
        lines.append("")
    return "\n".join(lines)


def default_out_dir(ds) -> Path:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("results") / f"{ds.scenario.name}-{ds.scenario.seed}-{stamp}"


def _check_warmup(duration_s: float, key: str) -> None:
    """Errors are scored after the warm-up (:data:`fgnav.metrics.DEFAULT_WARMUP_S`): refuse a
    run with no epoch after it before anything is computed."""
    from fgnav.metrics import DEFAULT_WARMUP_S
    from fgnav.scenario import ScenarioError

    if duration_s <= DEFAULT_WARMUP_S:
        raise ScenarioError(key, f"the run ({duration_s:g} s) must be longer than the"
                            f" {DEFAULT_WARMUP_S:g} s warm-up after which errors are scored")


def main_run(args) -> int:
    from fgnav.dataset import load_dataset
    from fgnav.pipelines import REGISTRY, resolve_names
    from fgnav.report import write_report
    from fgnav.sim import simulate

    tty = sys.stderr.isatty() and not args.quiet
    say = _stderr_progress(tty)
    if args.pipelines == "list":
        resolve_names("all")
        for name, spec in REGISTRY.items():
            print(f"{name:24s} {spec.description}")
        return 0
    names = resolve_names(args.pipelines)
    if args.dataset is not None:
        if args.overrides or args.scenario:
            from fgnav.scenario import ScenarioError

            raise ScenarioError("dataset", "--dataset takes the scenario from the file; drop"
                                " SCENARIO and --set")
        ds = load_dataset(args.dataset)
    else:
        scenario = _load(args)
        _check_warmup(scenario.duration_s, "duration_s")
        ds = simulate(scenario, progress=say)
    _check_warmup(float(ds.t_gnss[-1]), "dataset")
    summary = describe_dataset(ds)
    print(summary)
    t0 = time.perf_counter()
    results, ctx = run_experiment(ds, names, progress=tty)
    report = build_report(ds, results, ctx)
    if getattr(args, "exponent_sweep", False):
        from fgnav.pipelines import exponent_sweep

        say("exponent sweep (thesis Table 6.1)")
        report["exponent_sweep"] = exponent_sweep(ctx)
    report["total_runtime_s"] = time.perf_counter() - t0
    md = render_markdown(report, summary)
    out = args.out or default_out_dir(ds)
    pj, _ = write_report(out, report, md)
    if getattr(args, "figures", True):
        try:
            from fgnav.plots import write_figures
        except ImportError:
            write_figures = None
        if write_figures is not None:
            write_figures(out, ds, results, ctx)
    print()
    print(md[md.index("Host position errors"):])
    print(f"wrote {pj.parent}/ (report.json, report.md)")
    return 0
