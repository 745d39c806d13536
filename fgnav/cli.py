"""The ``fgnav`` command line: ``fgnav simulate``, ``fgnav run``, ``fgnav sweep``, ``fgnav bench``
(see ``fgnav --help``).

Configuration errors (unknown key, wrong type, impossible value, unreadable dataset) print one
line naming the key and the reason and exit with status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path

from fgnav import __version__
from fgnav.apps.fuse import PIPELINES as FUSE_PIPELINES
from fgnav.apps.fuse import run_fuse
from fgnav.apps.realdata import GNSS_PIPELINES, UWB2D_PIPELINES, run_realdata
from fgnav.bench import bench_to_file, format_summary
from fgnav.config import EstimatorConfig
from fgnav.errors import ConfigError, FgnavError
from fgnav.experiment import (
    check_warmup,
    default_out_dir,
    describe_dataset,
    run,
    shape_of_dataset,
    shape_of_scenario,
)
from fgnav.measurements import load_dataset, npz_path, save_dataset
from fgnav.measurements.librsf import is_librsf_text
from fgnav.outputs import RunFolder, check_output_file, check_writable_dir
from fgnav.pipelines import catalogue, resolve_names
from fgnav.pipelines.checks import check_fit, drop_unfit
from fgnav.scenario import load_scenario, parse_override
from fgnav.sim import check_memory, simulate

EXIT_CONFIG = 2

REAL_DATA_OUTPUTS = ("report.json", "report.md", "*.png", "positions_*.csv")
"""Files ``fgnav gnss`` and ``fgnav fuse`` write into their folder (a previous run's are
removed first)."""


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
    check_output_file(args.output, "--output")
    out = check_output_file(npz_path(args.output), "--output")
    check_memory(scenario)
    say = _stderr_progress(not args.quiet and sys.stderr.isatty())
    ds = simulate(scenario, progress=say)
    path = save_dataset(ds, out)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
    print(describe_dataset(ds))
    return 0


def _fitting(names, config, shape, asked) -> list[str]:
    """Named pipelines must all fit the data (else exit 2); from a default set (``asked`` None)
    the ones that cannot run are left out, with a note."""
    if asked is not None:
        check_fit(names, config, shape)
        return names
    kept, dropped = drop_unfit(names, config, shape)
    for name, why in dropped.items():
        print(f"fgnav: note: {name} left out of the default set: {why}", file=sys.stderr)
    if not kept:
        check_fit(names, config, shape)  # nothing fits: say why
    return kept


def cmd_run(args) -> int:
    librsf = args.dataset is not None and is_librsf_text(args.dataset)
    if args.pipelines == "list":
        if librsf:
            print("GNSS (pseudorange3):", ", ".join(GNSS_PIPELINES))
            print("2-D UWB (range2):   ", ", ".join(UWB2D_PIPELINES))
            return 0
        for name, spec in catalogue().items():
            print(f"{name:24s} {spec.description}")
        return 0
    tty = sys.stderr.isatty() and not args.quiet
    say = _stderr_progress(tty)
    if librsf:
        if args.scenario or args.overrides or args.seed is not None or args.duration is not None:
            raise ConfigError("dataset", "a libRSF file is recorded data: drop SCENARIO, --set,"
                              " --seed and --duration")
        out = args.out or Path("results/realdata")
        with RunFolder(out, "--out", REAL_DATA_OUTPUTS):
            report = run_realdata(args.dataset, args.truth, args.pipelines, out, args.figures,
                                  say)
        print(f"wrote {out}/ (report.json, report.md)")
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
        if args.exponent_sweep and ds.truth is None:
            raise ConfigError("exponent-sweep", "the exponent sweep scores against truth, and"
                              " the dataset has none")
        base = ds.scenario.estimators if ds.scenario is not None else EstimatorConfig()
        config = base.with_overrides([parse_override(o) for o in args.overrides])
        names = _fitting(resolve_names(args.pipelines, truth=ds.truth is not None), config,
                         shape_of_dataset(ds), args.pipelines)
        out = args.out if args.out is not None else default_out_dir(ds)
        check_writable_dir(out, "--out", create=False)
    else:
        scenario = _load(args)
        check_warmup(scenario.duration_s, "duration_s")
        config = scenario.estimators
        names = _fitting(resolve_names(args.pipelines), config, shape_of_scenario(scenario),
                         args.pipelines)
        out = args.out if args.out is not None else default_out_dir(scenario)
        check_writable_dir(out, "--out", create=False)
        check_memory(scenario)
        ds = simulate(scenario, progress=say)
    if not ds.t_gnss_s.size:
        raise ConfigError("dataset", "it has no GNSS epoch: nothing can be scored or solved")
    check_warmup(float(ds.t_gnss_s[-1] - ds.t_imu_s[0]), "dataset")
    print(describe_dataset(ds))
    outcome = run(ds, names, config, out=out, exponent_sweep_table=args.exponent_sweep,
                  figures=args.figures, progress=tty, say=say)
    md = outcome.markdown
    print()
    print(md[md.index("Host position errors"):])
    print(f"wrote {outcome.out_dir}/ (report.json, report.md)")
    for w in outcome.report["warnings"]:
        print(f"fgnav: warning: {w}", file=sys.stderr)
    failed = [p["name"] for p in outcome.report["pipelines"] if p.get("status") == "failed"]
    if failed:
        print(f"fgnav: {len(failed)} pipeline(s) failed: {', '.join(failed)} (see report.md)",
              file=sys.stderr)
    return outcome.status


def cmd_sweep(args) -> int:
    from fgnav.sweep import run_sweep  # imported on use: Dask takes a second to import

    return run_sweep(args.grid, workers=args.workers, scheduler=args.scheduler, out=args.out,
                     retry_failed=args.retry_failed, figures=args.figures,
                     progress=not args.quiet)


def cmd_bench(args) -> int:
    say = _stderr_progress(not args.quiet)
    scenario = _load(args)  # default thesis_8sats
    check_warmup(scenario.duration_s, "duration_s")
    check_output_file(args.out, "--out")
    check_memory(scenario)
    names = resolve_names(args.pipelines) if args.pipelines else None
    doc = bench_to_file(scenario, args.out, pipelines=names, rwgh_epochs=args.rwgh_epochs,
                        progress=say)
    print(format_summary(doc))
    print(f"wrote {args.out}")
    return 0


def cmd_gnss(args) -> int:
    from fgnav.apps.gnss import run_gnss, signals_text  # on use: its RINEX reader is slow

    with RunFolder(args.out, "--out", REAL_DATA_OUTPUTS + ("satellites.csv",)):
        report = run_gnss(args.obs, args.nav, marker=args.marker, systems=args.systems,
                          overrides=args.overrides, out_dir=args.out, figures=args.figures)
    print(signals_text(report))
    for r in report["solutions"]:
        h, v = r["rmse_h_m"], r["rmse_v_m"]
        err = "" if h is None else f"  RMS h {h:.2f} m, v {v:.2f} m"
        print(f"{r['name']:16s} {r['mode']:8s} {r['n_epochs']:5d} epochs{err}")
    print(f"wrote {args.out}/report.json")
    return 0


def _floats(text: str, n: int, option: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != n:
        raise ConfigError(option, f"expected {n} comma-separated numbers, got {text!r}")
    return vals


def cmd_fuse(args) -> int:
    if args.pipelines == "list":
        for name, (est, kernel, modes) in FUSE_PIPELINES.items():
            print(f"{name:14s} {est} with fix kernel {kernel}; rows: {', '.join(modes)}")
        return 0
    gap = None if args.gap is None else _floats(args.gap, 2, "--gap")
    origin = None if args.origin is None else _floats(args.origin, 3, "--origin")
    with RunFolder(args.out, "--out", REAL_DATA_OUTPUTS):
        report = run_fuse(args.imu_file, args.fixes_file, every=args.every, offset=args.offset,
                          pipelines=args.pipelines, out=args.out, gap=gap,
                          imu_metadata=args.imu_metadata, fix_sd_m=args.fix_sd_m,
                          origin_lla_deg=origin, figures=args.figures,
                          white_noise=args.white_noise,
                          progress=_stderr_progress(not args.quiet))
    for p in report["pipelines"]:
        s = p["held_out"]
        if not s["n"]:
            print(f"{p['name']:12s} {p['mode']:8s} held-out n=0")
            continue
        print(f"{p['name']:12s} {p['mode']:8s} held-out n={s['n']}: rmse_h {s['rmse_h_m']:.3f} m,"
              f" p95 {s['p95_h_m']:.3f}, max {s['max_h_m']:.3f}, rmse_v {s['rmse_v_m']:.3f}")
    print(f"wrote {args.out}/report.json")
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
                    help="grid file (TOML), or a shipped grid name (fgnav/scenarios/sweep_*.toml)")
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

    pg = sub.add_parser(
        "gnss",
        help="SPP and GNSS factor graphs on a RINEX 3 observation + navigation pair",
        description="Per-epoch SPP and the static/kinematic GNSS factor graphs (iSAM2 causal,"
        " batch smoothed) on real RINEX 3 data, scored against --marker. Writes report.json,"
        " report.md, positions_*.csv, satellites.csv and figures into --out (docs/gnss.md).",
    )
    pg.add_argument("obs", type=Path, help="RINEX 3 observation file")
    pg.add_argument("nav", type=Path, help="RINEX 3 broadcast navigation file")
    pg.add_argument("--marker", default=None, metavar="X,Y,Z",
                    help="surveyed ECEF position [m] to score against")
    pg.add_argument("--systems", default="GE", choices=("G", "E", "GE"),
                    help="constellations (default GE)")
    pg.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="gnss.* option, e.g. gnss.troposphere=false;"
                    " repeatable")
    pg.add_argument("--out", type=Path, default=Path("results/gnss"),
                    help="output folder (default results/gnss)")
    pg.add_argument("--no-figures", dest="figures", action="store_false", help="skip the PNGs")
    pg.set_defaults(func=cmd_gnss)
    pf = sub.add_parser(
        "fuse",
        help="loosely coupled IMU + position fixes on a real log (default: gtsam's KITTI log)",
        description="Fuse an IMU log with position fixes (factor graph and EKF), using only fix"
        " i with i %% EVERY == OFFSET and scoring on the others. Files: KITTI format or the"
        " generic CSV of fgnav/measurements/imufix.py; 'kitti' = the files shipped with gtsam."
        " See docs/fuse.md.",
    )
    pf.add_argument("imu_file", nargs="?", default="kitti", help="IMU log (default kitti)")
    pf.add_argument("fixes_file", nargs="?", default="kitti",
                    help="position fixes (default kitti)")
    pf.add_argument("--every", type=_positive_int, default=10, metavar="K",
                    help="use fix i iff i %% K == J (default 10)")
    pf.add_argument("--offset", type=int, default=0, metavar="J", help="(default 0)")
    pf.add_argument("--gap", default=None, metavar="START,DURATION",
                    help="also hold out every fix in [START, START+DURATION) s after the"
                    " first fix")
    pf.add_argument("--pipelines", default=None,
                    help="comma-separated (graph:none, graph:huber, ekf:none, ...), 'all', or"
                    " 'list'")
    pf.add_argument("--imu-metadata", default=None, metavar="FILE",
                    help="IMU noise in KITTI metadata format (default: gtsam's, kitti IMU only)")
    pf.add_argument("--fix-sd-m", type=float, default=None, metavar="M",
                    help="fix 1-sigma per axis [m] when the fix file has none (required then;"
                    " for kitti: 0.02, the OXTS RT3003 RTK specification)")
    pf.add_argument("--white-noise", choices=("log", "metadata"), default=None,
                    help="IMU white-noise densities from the log itself (Allan deviation at the"
                    " sampling interval; the default with gtsam's metadata) or from the metadata"
                    " file (the default with --imu-metadata)")
    pf.add_argument("--origin", default=None, metavar="LAT,LON,H",
                    help="fix-frame origin [deg, deg, m] (default: Karlsruhe, for kitti)")
    pf.add_argument("--out", type=Path, default=Path("fuse-out"), help="output folder")
    pf.add_argument("--no-figures", dest="figures", action="store_false", help="skip the PNGs")
    pf.add_argument("-q", "--quiet", action="store_true", help="no progress messages")
    pf.set_defaults(func=cmd_fuse)
    return p


def _terminate(signum, frame):
    """SIGTERM: unwind like Ctrl-C, so atomic writes remove their temporary files."""
    raise SystemExit(128 + signum)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command != "sweep" and threading.current_thread() is threading.main_thread():
        # sweeps manage their own workers' signals (fgnav.sweep.cluster)
        signal.signal(signal.SIGTERM, _terminate)
    try:
        return int(args.func(args) or 0)
    except FgnavError as exc:
        print(f"fgnav: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except OSError as exc:  # e.g. a disk filling up mid-run: the atomic writes left nothing
        where = f" '{exc.filename}'" if exc.filename else ""
        print(f"fgnav: error: cannot write{where}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("fgnav: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
