"""The ``fgnav`` command line: ``fgnav simulate``, ``fgnav run``, ``fgnav sweep``, ``fgnav bench``
(see ``fgnav --help``).

Configuration errors (unknown key, wrong type, impossible value, unreadable dataset) print one
line naming the key and the reason and exit with status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from fgnav.apps.realdata import run_realdata
from fgnav.bench import bench_to_file, format_summary
from fgnav.config import EstimatorConfig
from fgnav.errors import ConfigError, FgnavError
from fgnav.experiment import check_warmup, describe_dataset, run
from fgnav.measurements import load_dataset, save_dataset
from fgnav.measurements.librsf import is_librsf_text
from fgnav.pipelines import catalogue, resolve_names
from fgnav.scenario import load_scenario, parse_override
from fgnav.sim import simulate

EXIT_CONFIG = 2


def _scenario_args(p: argparse.ArgumentParser, *, optional: bool) -> None:
    p.add_argument(
        "scenario",
        nargs="?" if optional else None,
        default=None,
        help="scenario TOML file or shipped name (thesis_8sats, thesis_6sats, thesis_3sats,"
        " thesis_1sat, quick)" + ("; default thesis_8sats" if optional else ""),
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario key (TOML value syntax), e.g. --set gnss.host_visible=3;"
        " repeatable",
    )
    p.add_argument("--seed", type=int, default=None, help="random seed (overrides the scenario)")
    p.add_argument(
        "--duration", type=float, default=None, metavar="S", help="duration [s] (overrides)"
    )


def _load(args):
    return load_scenario(args.scenario, args.overrides, seed=args.seed, duration_s=args.duration)


def _stderr_progress(enabled: bool):
    t0 = time.perf_counter()

    def say(msg: str) -> None:
        if enabled:
            print(f"[{time.perf_counter() - t0:7.1f} s] {msg}", file=sys.stderr, flush=True)

    return say


def cmd_simulate(args) -> int:
    scenario = _load(args)
    say = _stderr_progress(not args.quiet and sys.stderr.isatty())
    ds = simulate(scenario, progress=say)
    path = save_dataset(ds, args.output)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
    print(describe_dataset(ds))
    return 0


def cmd_run(args) -> int:
    if args.pipelines == "list":
        for name, spec in catalogue().items():
            print(f"{name:24s} {spec.description}")
        return 0
    tty = sys.stderr.isatty() and not args.quiet
    say = _stderr_progress(tty)
    if args.dataset is not None and is_librsf_text(args.dataset):
        if args.scenario or args.overrides or args.seed is not None or args.duration is not None:
            raise ConfigError("dataset", "a libRSF file is recorded data: drop SCENARIO, --set,"
                              " --seed and --duration")
        report = run_realdata(args.dataset, args.truth, args.pipelines,
                              args.out or Path("results/realdata"), args.figures, say)
        print(f"wrote {args.out or 'results/realdata'}/ (report.json, report.md)")
        return report["status"]
    if args.truth is not None:
        raise ConfigError("truth", "--truth scores a libRSF text dataset; an .npz holds its own")
    if args.dataset is not None:
        if args.scenario:
            raise ConfigError("dataset", "--dataset takes the data from the file; drop SCENARIO")
        if args.seed is not None or args.duration is not None:
            raise ConfigError("dataset", "--seed and --duration choose what to simulate; a"
                              " recorded dataset has neither (drop them)")
        ds = load_dataset(args.dataset)
        base = ds.scenario.estimators if ds.scenario is not None else EstimatorConfig()
        config = base.with_overrides([parse_override(o) for o in args.overrides])
        names = resolve_names(args.pipelines, truth=ds.truth is not None)
    else:
        scenario = _load(args)
        names = resolve_names(args.pipelines)
        check_warmup(scenario.duration_s, "duration_s")
        ds = simulate(scenario, progress=say)
        config = scenario.estimators
    check_warmup(float(ds.t_gnss_s[-1]) if ds.t_gnss_s.size else 0.0, "dataset")
    print(describe_dataset(ds))
    outcome = run(ds, names, config, out=args.out, exponent_sweep_table=args.exponent_sweep,
                  figures=args.figures, progress=tty, say=say)
    md = outcome.markdown
    print()
    print(md[md.index("Host position errors"):])
    print(f"wrote {outcome.out_dir}/ (report.json, report.md)")
    failed = [p["name"] for p in outcome.report["pipelines"] if p.get("status") == "failed"]
    if failed:
        print(f"fgnav: {len(failed)} pipeline(s) failed: {', '.join(failed)} (see report.md)",
              file=sys.stderr)
    return outcome.status


def cmd_sweep(args) -> int:
    from fgnav.sweep import main_sweep

    return main_sweep(args)


def cmd_bench(args) -> int:
    say = _stderr_progress(not args.quiet)
    scenario = _load(args)  # default thesis_8sats
    check_warmup(scenario.duration_s, "duration_s")
    names = resolve_names(args.pipelines) if args.pipelines else None
    doc = bench_to_file(scenario, args.out, pipelines=names, rwgh_epochs=args.rwgh_epochs,
                        progress=say)
    print(format_summary(doc))
    print(f"wrote {args.out}")
    return 0


def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {n}")
    return n


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fgnav",
        description="Cooperative navigation of UAV swarms in NLOS environments: simulate, run the"
        " thesis EKF and GTSAM factor-graph pipelines, compare.",
    )
    from fgnav import __version__

    p.add_argument("--version", action="version", version=f"fgnav {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    ps = sub.add_parser("simulate", help="simulate a scenario and write a dataset (.npz)")
    _scenario_args(ps, optional=False)
    ps.add_argument("-o", "--output", required=True, type=Path, help="output .npz file")
    ps.add_argument("-q", "--quiet", action="store_true", help="no progress messages")
    ps.set_defaults(func=cmd_simulate)

    pr = sub.add_parser("run", help="run the estimation pipelines on a scenario and report")
    _scenario_args(pr, optional=True)
    pr.add_argument(
        "--dataset", type=Path, default=None, help="use this .npz instead of simulating"
    )
    pr.add_argument(
        "--pipelines",
        default=None,
        help="comma-separated pipeline names (estimator:nlos), 'all', or 'list' to show them",
    )
    pr.add_argument("--truth", type=Path, default=None,
                    help="ground-truth file of a libRSF text --dataset (scoring only)")
    pr.add_argument("--out", type=Path, default=None, help="run folder (default results/...)")
    pr.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    pr.add_argument(
        "--exponent-sweep",
        action="store_true",
        help="also run ekf:irwgh with weight exponents 2, 4, 6, 8, 10 (thesis Table 6.1)",
    )
    pr.add_argument("--no-figures", dest="figures", action="store_false", help="skip the PNGs")
    pr.set_defaults(func=cmd_run)

    pw = sub.add_parser(
        "sweep",
        help="run a grid of scenarios x seeds x pipelines on Dask (resumable)",
        description="Run every grid point x seed of GRID.toml as one Dask task, one record per"
        " finished task (an interrupted sweep resumes), then write aggregate.csv/.md and"
        " figures. GRID.toml format: see fgnav/sweep.py (shipped: fgnav/scenarios/sweep_*.toml)."
        " Exit status 1 when some task failed, 2 on a bad grid file.",
    )
    pw.add_argument("grid", type=Path,
                    help="grid file (TOML), or a shipped grid name (sweep_quick, sweep_thesis)")
    where = pw.add_mutually_exclusive_group()
    where.add_argument("--workers", type=_positive_int, default=None, metavar="N",
                       help="worker processes of the local Dask cluster (default: CPU count)")
    where.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="use a running Dask scheduler (tcp://host:8786) instead")
    pw.add_argument("--out", type=Path, default=None,
                    help="output folder (default results/sweep-<grid name>)")
    pw.add_argument("--retry-failed", action="store_true",
                    help="run again the tasks recorded as failed")
    pw.add_argument("--no-figures", dest="figures", action="store_false", help="skip the PNGs")
    pw.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    pw.set_defaults(func=cmd_sweep)

    pb = sub.add_parser(
        "bench",
        help="time simulation, every pipeline and RWGH on the full thesis scenario",
        description="Benchmarks on one simulated dataset (default thesis_8sats, 3600 s):"
        " simulation stages, EKF pipelines, classic vs improved RWGH per epoch, graph pipelines"
        " when registered. Writes bench.json (atomically).",
    )
    _scenario_args(pb, optional=True)
    pb.add_argument("-o", "--out", type=Path, default=Path("bench.json"),
                    help="output JSON file (default bench.json)")
    pb.add_argument("--pipelines", default=None,
                    help="comma-separated pipelines to time, or 'all' (default: every EKF"
                    " pipeline and each graph estimator's oracle and irwgh)")
    pb.add_argument("--rwgh-epochs", type=_positive_int, default=200, metavar="N",
                    help="UWB epochs timed for classic vs improved RWGH (default 200)")
    pb.add_argument("-q", "--quiet", action="store_true", help="no progress messages")
    pb.set_defaults(func=cmd_bench)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except FgnavError as exc:
        print(f"fgnav: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except KeyboardInterrupt:
        print("fgnav: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
