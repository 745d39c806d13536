"""Monte Carlo sweeps on Dask: ``fgnav sweep GRID.toml`` (grid points x seeds x pipelines).

Every combination of the grid's scenario values (a grid point) and every seed is one
independent task: simulate the dataset once, run every pipeline on it, record each pipeline's
metrics. Tasks run on Dask distributed, on a local process cluster or on a running scheduler;
each finished task's record is written atomically, so an interrupted sweep resumes where it
stopped. The records are then aggregated over seeds (mean and sample std of the host RMSE and
of the improvement factors against a reference pipeline) and plotted. The grid format, the
record keys and the statistics are described in ``docs/sweep.md``.

Modules: :mod:`~fgnav.sweep.grid` (grid file, tasks), :mod:`~fgnav.sweep.tasks` (one task,
its record, the records folder), :mod:`~fgnav.sweep.cluster` (Dask), :mod:`~fgnav.sweep.aggregate`
(records -> table), :mod:`~fgnav.sweep.plots` (figures), :mod:`~fgnav.sweep.runner` (the
whole sweep).
"""

from fgnav.jsonio import jsonable
from fgnav.sweep.aggregate import Aggregate, aggregate, write_aggregates
from fgnav.sweep.cluster import SchedulerError, dask_client, local_workers
from fgnav.sweep.grid import (
    GridError,
    SweepSpec,
    Task,
    default_out_dir,
    expand_tasks,
    load_grid,
    task_id,
)
from fgnav.sweep.plots import plot_aggregates
from fgnav.sweep.runner import SweepOutcome, execute_sweep, run_sweep
from fgnav.sweep.tasks import RECORD_FORMAT, load_records, record_problem, run_task, write_record

__all__ = [
    "run_sweep", "execute_sweep", "SweepOutcome",
    "GridError", "SweepSpec", "Task", "load_grid", "expand_tasks", "task_id", "default_out_dir",
    "RECORD_FORMAT", "run_task", "write_record", "load_records", "record_problem",
    "Aggregate", "aggregate", "write_aggregates", "plot_aggregates",
    "SchedulerError", "dask_client", "local_workers",
    "jsonable",
]
