"""A whole sweep: expand the grid, run the tasks not yet recorded, aggregate, plot.

:func:`execute_sweep` is the library function (a checked :class:`~fgnav.sweep.grid.SweepSpec`
in, a :class:`SweepOutcome` out); :func:`run_sweep` is what ``fgnav sweep`` does (a grid file
in, messages on stdout/stderr, an exit status out). A script that calls either with a local
cluster must guard its entry point with ``if __name__ == "__main__":``: the cluster starts its
worker processes by ``spawn``.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from fgnav import __version__
from fgnav.jsonio import write_json
from fgnav.outputs import RunFolder
from fgnav.scenario import ScenarioError
from fgnav.sweep.aggregate import Aggregate, aggregate, write_aggregates
from fgnav.sweep.cluster import SchedulerError, run_on_dask
from fgnav.sweep.grid import SweepSpec, Task, default_out_dir, expand_tasks, load_grid
from fgnav.sweep.plots import plot_aggregates
from fgnav.sweep.tasks import is_ok, load_records, record_path, write_record

__all__ = ["SweepOutcome", "execute_sweep", "run_sweep", "EXIT_OK", "EXIT_FAILED_TASKS",
           "EXIT_CONFIG", "EXIT_INTERRUPTED"]

EXIT_OK = 0
EXIT_FAILED_TASKS = 1
EXIT_CONFIG = 2
EXIT_INTERRUPTED = 130


@dataclass(frozen=True)
class SweepOutcome:
    """What :func:`execute_sweep` did.

    Attributes
    ----------
    out_dir : Path
    n_tasks : int
        Tasks of the grid.
    n_skipped : int
        Tasks not run because an earlier run recorded them.
    n_run, n_ok, n_failed : int
        Tasks run now, and how many of those succeeded / failed.
    interrupted : bool
        True when a KeyboardInterrupt stopped the run: then nothing is aggregated.
    aggregate : Aggregate or None
        The aggregate of every record of the grid (None when interrupted).
    files : list of Path
        The aggregate files and figures written.
    """

    out_dir: Path
    n_tasks: int
    n_skipped: int
    n_run: int
    n_ok: int
    n_failed: int
    interrupted: bool
    aggregate: Aggregate | None
    files: list[Path]

    @property
    def n_unsuccessful(self) -> int:
        """Tasks of the grid that did not succeed, counting every record (0 if interrupted)."""
        return self.aggregate.n_unsuccessful if self.aggregate is not None else 0


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _write_manifest(out_dir: Path, spec: SweepSpec, tasks: list[Task]) -> None:
    write_json(out_dir / "sweep.json", {
        "format": "fgnav-sweep/1", "fgnav_version": __version__, "grid_file": str(spec.path),
        "grid_toml": spec.text, "base": str(spec.base_path), "pipelines": list(spec.pipelines),
        "reference": spec.reference, "seeds": list(spec.seeds), "grid_keys": spec.grid_keys,
        "tasks": [{"task_id": t.task_id, "point": t.point, "seed": t.seed} for t in tasks],
    })


def _failure_line(t: Task, rec: dict) -> str:
    err = rec["errors"][0] if rec["errors"] else {"stage": "metrics", "pipeline": None,
                                                  "type": "?", "message": "no result rows"}
    where = err["stage"] + (f" {err['pipeline']}" if err["pipeline"] else "")
    return (f"task {t.task_id} {t.point} seed {t.seed} failed in {where}:"
            f" {err['type']}: {err['message']}")


def execute_sweep(spec: SweepSpec, out_dir: Path, *, workers: int | None = None,
                  scheduler: str | None = None, retry_failed: bool = False,
                  progress: bool = False, figures: bool = True,
                  say: Callable[[str], None] | None = None,
                  warn: Callable[[str], None] | None = None) -> SweepOutcome:
    """Run (or resume) a sweep into ``out_dir``, then write the aggregates and figures.

    Parameters
    ----------
    spec : SweepSpec
    out_dir : Path
        Created if needed; holds ``sweep.json``, ``records/``, the aggregates and figures.
    workers : int, optional
        Worker processes of the local cluster (default: the usable CPUs), capped at the number
        of tasks to run. Ignored with ``scheduler``.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:8786``) instead of a local cluster.
    retry_failed : bool
        Run again the tasks whose record is not ok (failed, empty, or unusable).
    progress : bool
        tqdm progress bar on stderr.
    figures : bool
        Write the PNG figures.
    say : callable(str), optional
        Status messages (default: none).
    warn : callable(str), optional
        Warnings, e.g. a record left out of the aggregates (default: printed on stderr).

    Returns
    -------
    SweepOutcome
        On KeyboardInterrupt the finished tasks' records stand, the unfinished tasks are
        cancelled, nothing is aggregated and ``interrupted`` is True.

    Raises
    ------
    GridError
        A grid point's scenario is invalid (nothing has run).
    SchedulerError
        ``scheduler`` cannot be reached.
    """
    out_dir = Path(out_dir)
    tasks = expand_tasks(spec)  # a grid that cannot expand is refused before the folder exists
    # One sweep per folder at a time; the records of earlier runs are what it resumes from.
    with RunFolder(out_dir, "--out", owned=()):
        return _execute_locked(spec, tasks, out_dir, workers=workers, scheduler=scheduler,
                               retry_failed=retry_failed, figures=figures, progress=progress,
                               say=say, warn=warn)


def _execute_locked(spec, tasks, out_dir, *, workers, scheduler, retry_failed, figures,
                    progress, say, warn) -> SweepOutcome:
    say = say or (lambda _msg: None)
    warn = warn or _stderr
    _write_manifest(out_dir, spec, tasks)
    done = load_records(out_dir)
    todo = [t for t in tasks if t.task_id not in done
            or (retry_failed and not is_ok(done[t.task_id]))]
    n_skip = len(tasks) - len(todo)
    say(f"{len(tasks)} tasks ({len(spec.points())} grid points x {len(spec.seeds)} seeds,"
        f" {len(spec.pipelines)} pipelines each): {n_skip} already recorded, {len(todo)} to run")
    run_id = uuid.uuid4().hex
    counts = {"ok": 0, "failed": 0}

    def on_record(t: Task, rec: dict) -> str | None:
        rec["sweep_run_id"] = run_id
        rec["attempt"] = int(done.get(t.task_id, {}).get("attempt", 0)) + 1
        write_record(out_dir, rec)
        ok = is_ok(rec)
        counts["ok" if ok else "failed"] += 1
        return None if ok else _failure_line(t, rec)

    def outcome(interrupted: bool, agg: Aggregate | None, files: list[Path]) -> SweepOutcome:
        return SweepOutcome(out_dir, len(tasks), n_skip, counts["ok"] + counts["failed"],
                            counts["ok"], counts["failed"], interrupted, agg, files)

    if todo:
        try:
            run_on_dask(todo, on_record, workers=workers, scheduler=scheduler,
                        progress=progress, say=say)
        except KeyboardInterrupt:
            return outcome(True, None, [])
    agg = aggregate(spec, tasks, load_records(out_dir))
    for tid, problem in agg.skipped.items():
        warn(f"{record_path(out_dir, tid)}: record left out of the aggregates: {problem}"
             " (delete it, or rerun with --retry-failed, to run its task again)")
    files = write_aggregates(out_dir, spec, agg)
    if figures:
        files += plot_aggregates(out_dir, spec, agg.rows)
    return outcome(False, agg, files)


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM (a batch system's stop) ends the block like Ctrl-C (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def on_term(signum, frame):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def run_sweep(grid: Path, *, workers: int | None, scheduler: str | None, out: Path | None,
              retry_failed: bool, figures: bool, progress: bool) -> int:
    """``fgnav sweep``: run (or resume) the sweep of a grid file; returns the exit status.

    Parameters
    ----------
    grid : Path
        Grid file, or the name of a shipped grid (``sweep_quick``).
    workers : int or None
        Worker processes of the local cluster (None: the usable CPUs); capped at the tasks to
        run.
    scheduler : str or None
        Address of a running Dask scheduler instead (not together with ``workers``).
    out : Path or None
        Output folder (None: ``results/sweep-<name>``).
    retry_failed : bool
        Run again the tasks whose record is not ok.
    figures : bool
        Write the PNG figures.
    progress : bool
        Status messages on stderr, and a progress bar when stderr is a terminal.

    Returns
    -------
    int
        0 when every task succeeded; 1 when some failed or their record was unusable (the
        records and aggregates are written); 2 on a bad grid file, bad arguments or an
        unreachable scheduler (one line on stderr, nothing run); 130 when interrupted (Ctrl-C
        or SIGTERM; finished records stand, the same call resumes).
    """
    def say(msg: str) -> None:
        if progress:
            _stderr(msg)

    def error(msg: str) -> int:
        _stderr(f"fgnav sweep: error: {msg}")
        return EXIT_CONFIG

    if workers is not None and scheduler is not None:
        return error("give either workers (a local cluster) or a scheduler, not both")
    if workers is not None and workers < 1:
        return error(f"workers must be >= 1, got {workers}")
    try:
        with _sigterm_as_interrupt():
            spec = load_grid(grid)
            res = execute_sweep(spec, out or default_out_dir(spec), workers=workers,
                                scheduler=scheduler, retry_failed=retry_failed,
                                progress=progress and sys.stderr.isatty(), figures=figures,
                                say=say, warn=lambda m: _stderr(f"fgnav sweep: warning: {m}"))
    except (ScenarioError, SchedulerError) as exc:
        return error(str(exc))
    except KeyboardInterrupt:
        _stderr("fgnav sweep: interrupted; run the same command again to resume")
        return EXIT_INTERRUPTED
    if res.interrupted:
        _stderr(f"fgnav sweep: interrupted; {res.n_skipped + res.n_run} of {res.n_tasks} tasks"
                f" recorded in {res.out_dir}/records; run the same command again to resume")
        return EXIT_INTERRUPTED
    print((res.out_dir / "aggregate.md").read_text())
    print(f"wrote {res.out_dir}/: {res.n_tasks} tasks ({res.n_skipped} from earlier runs,"
          f" {res.n_run} run now), aggregate.csv, aggregate.md, {len(res.files) - 2} figures")
    if res.n_unsuccessful:
        _stderr(f"fgnav sweep: {res.n_unsuccessful} task(s) failed; their records hold the"
                " errors (rerun with --retry-failed to try them again)")
        return EXIT_FAILED_TASKS
    return EXIT_OK
