"""Sweep grid files: parse and check ``GRID.toml``, expand it into tasks (grid point x seed).

The file format is described in ``docs/sweep.md``. Every check that can be made before a task
runs is made here: the file's structure, the pipeline names, the scenario key names
(:func:`load_grid`), and every grid point x seed loaded as a scenario (:func:`expand_tasks`).
A problem raises :class:`GridError` naming the grid file's key.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import tomli_w

from fgnav.metrics import DEFAULT_WARMUP_S
from fgnav.pipelines import resolve_names
from fgnav.scenario import (
    SCENARIO_DIR,
    Scenario,
    ScenarioError,
    load_scenario,
    resolve_scenario_path,
    scenario_to_dict,
)

__all__ = ["GridError", "SweepSpec", "Task", "load_grid", "expand_tasks", "task_id",
           "default_out_dir"]

_TOP_KEYS = ("name", "description", "base", "duration_s", "seeds", "pipelines", "reference",
             "warmup_s", "grid", "set")


class GridError(ScenarioError):
    """A key of a sweep grid file is unknown, missing or has an impossible value.

    A :class:`~fgnav.scenario.ScenarioError` (a configuration error: exit status 2 at the CLI);
    ``key`` names the grid file's key (``grid.uwb.nlos_links``, ``seeds``, ...), ``path`` the
    file.
    """

    def __init__(self, path: str | Path, key: str, reason: str):
        super().__init__(key, reason)
        self.path = str(path)
        self.args = (f"{path}: key '{key}': {reason}",)


@dataclass(frozen=True)
class SweepSpec:
    """A parsed and checked grid file.

    Attributes
    ----------
    path : Path
        The grid file.
    name, description : str
        ``name`` defaults to the file's stem.
    base : str
        The ``base`` key as written; ``base_path`` the scenario file it resolves to.
    duration_s : float or None
        Duration override [s].
    seeds : tuple of int
    pipelines : tuple of str
        Resolved pipeline names, in run order.
    reference : str
        Pipeline of the improvement factors' numerator, one of ``pipelines``.
    warmup_s : float
        Seconds left out of the metrics.
    grid : tuple of (str, tuple)
        (dotted scenario key, values) in file order.
    fixed : tuple of (str, object)
        The ``[set]`` overrides.
    text : str
        The grid file's text.
    """

    path: Path
    name: str
    description: str
    base: str
    base_path: Path
    duration_s: float | None
    seeds: tuple[int, ...]
    pipelines: tuple[str, ...]
    reference: str
    warmup_s: float
    grid: tuple[tuple[str, tuple], ...]
    fixed: tuple[tuple[str, object], ...]
    text: str

    @property
    def grid_keys(self) -> list[str]:
        """The grid's scenario keys, in file order."""
        return [k for k, _ in self.grid]

    def points(self) -> list[dict]:
        """Grid points (key -> value): Cartesian product in file order, last key fastest."""
        keys = self.grid_keys
        return [dict(zip(keys, combo, strict=True))
                for combo in itertools.product(*(vals for _, vals in self.grid))]


@dataclass(frozen=True)
class Task:
    """One grid point x seed: the resolved scenario and what to run on it.

    ``scenario`` is :func:`fgnav.scenario.scenario_to_dict` of the validated scenario;
    ``task_id`` is :func:`task_id` of it.
    """

    task_id: str
    point: dict
    seed: int
    scenario: dict
    pipelines: tuple[str, ...]
    warmup_s: float

    def params(self) -> dict:
        """The small, picklable argument of :func:`fgnav.sweep.tasks.run_task`."""
        return {"task_id": self.task_id, "point": dict(self.point), "seed": self.seed,
                "scenario": self.scenario, "pipelines": list(self.pipelines),
                "warmup_s": self.warmup_s}


# ---- parsing ---------------------------------------------------------------------------------


def _flatten(table: dict, prefix: str) -> dict:
    """``{"gnss": {"host_visible": v}}`` and ``{"gnss.host_visible": v}`` -> the latter.

    Raises ``ValueError(key)`` for a key given twice.
    """
    out: dict = {}
    for k, v in table.items():
        key = f"{prefix}{k}"
        items = _flatten(v, key + ".") if isinstance(v, dict) else {key: v}
        for kk, vv in items.items():
            if kk in out:
                raise ValueError(kk)
            out[kk] = vv
    return out


def _toml_value(value) -> str:
    """A Python value as TOML value text, for a ``KEY=VALUE`` scenario override."""
    return tomli_w.dumps({"v": value}).split("=", 1)[1].strip()


def _resolve_base(path: Path, base) -> Path:
    if not isinstance(base, str) or not base:
        raise GridError(path, "base", f"expected a scenario name or file, got {base!r}")
    local = path.parent / base
    if local.is_file():
        return local.resolve()
    try:
        return resolve_scenario_path(base).resolve()
    except ScenarioError as exc:
        raise GridError(path, "base", exc.reason) from None


def _number(path: Path, key: str, value, *, lo: float = 0.0, lo_open: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise GridError(path, key, f"expected a finite number, got {value!r}")
    if value < lo or (lo_open and value == lo):
        raise GridError(path, key, f"must be {'>' if lo_open else '>='} {lo:g}, got {value!r}")
    return float(value)


def _seeds(path: Path, value) -> tuple[int, ...]:
    if isinstance(value, int) and not isinstance(value, bool):
        if value < 1:
            raise GridError(path, "seeds", f"a seed count must be >= 1, got {value}")
        return tuple(range(1, value + 1))
    if not isinstance(value, list) or not value:
        raise GridError(path, "seeds", f"expected a non-empty list of integers or a count N"
                        f" (seeds 1..N), got {value!r}")
    for s in value:
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise GridError(path, "seeds", f"seeds must be integers >= 0, got {s!r}")
    if len(set(value)) != len(value):
        raise GridError(path, "seeds", f"repeated seed in {value}")
    return tuple(value)


def _pipelines(path: Path, value) -> tuple[str, ...]:
    if isinstance(value, str):
        arg = None if value.strip() == "default" else value
    elif isinstance(value, list) and value and all(isinstance(v, str) for v in value):
        if len(set(value)) != len(value):
            raise GridError(path, "pipelines", f"repeated pipeline in {value}")
        arg = ",".join(value)
    else:
        raise GridError(path, "pipelines", "expected a non-empty list of pipeline names or"
                        f" 'all' / 'default', got {value!r}")
    try:
        return tuple(resolve_names(arg))
    except ScenarioError as exc:
        raise GridError(path, "pipelines", exc.reason) from None


def _scenario_keys() -> set[str]:
    """Every dotted key a scenario accepts (``gnss.host_visible``, ``duration_s``, ...)."""
    keys = set()
    for f in dataclasses.fields(Scenario):
        default = f.default_factory() if f.default is dataclasses.MISSING else f.default
        if dataclasses.is_dataclass(default):
            keys |= {f"{f.name}.{g.name}" for g in dataclasses.fields(default)}
        else:
            keys.add(f.name)
    return keys


def _check_scenario_key(path: Path, label: str, key: str, known: set[str]) -> None:
    if key == "seed":
        raise GridError(path, label, "the seed is set by the top-level 'seeds' list")
    if key not in known:
        section = key.split(".")[0]
        near = sorted(k for k in known if k.startswith(section + "."))
        hint = f" (known in {section}: {', '.join(near)})" if near else ""
        raise GridError(path, label, f"unknown scenario key '{key}'{hint}")


def _find_grid_file(path: Path) -> Path:
    """``path`` itself, or a bare name of a grid shipped with the scenarios."""
    if path.is_file() or path.parent != Path("."):
        return path
    for cand in (SCENARIO_DIR / path.name, SCENARIO_DIR / f"{path.name}.toml"):
        if cand.is_file():
            return cand
    return path


def _grid_and_fixed(path: Path, data: dict) -> tuple[list, dict]:
    known = _scenario_keys()
    tables = {}
    for section in ("grid", "set"):
        table = data.get(section, {})
        if not isinstance(table, dict):
            raise GridError(path, section, f"expected a table, got {table!r}")
        try:
            tables[section] = _flatten(table, "")
        except ValueError as exc:
            raise GridError(path, f"{section}.{exc.args[0]}", "given twice") from None
        for key in tables[section]:
            _check_scenario_key(path, f"{section}.{key}", key, known)
    grid = []
    for key, values in tables["grid"].items():
        label = f"grid.{key}"
        if not isinstance(values, list) or not values:
            raise GridError(path, label, f"expected a non-empty list of values, got {values!r}")
        if any(isinstance(v, dict) for v in values):
            raise GridError(path, label, "values must be numbers, strings, booleans or lists")
        if len({_toml_value(v) for v in values}) != len(values):
            raise GridError(path, label, f"repeated value in {values}")
        if key in tables["set"]:
            raise GridError(path, label, "also given in [set]")
        grid.append((key, tuple(values)))
    return grid, tables["set"]


def load_grid(path: str | Path) -> SweepSpec:
    """Read and check a grid file.

    Parameters
    ----------
    path : str or Path
        A grid file, or the bare name of a grid shipped with the scenarios (``sweep_quick``).

    Returns
    -------
    SweepSpec

    Raises
    ------
    GridError
        Unreadable or malformed file, unknown or missing key, wrong type, unknown pipeline or
        scenario key. The scenario values of the grid points are checked by
        :func:`expand_tasks`.
    """
    path = _find_grid_file(Path(path))
    try:
        text = path.read_text()
    except OSError as exc:
        raise GridError(path, "grid file", f"cannot read it: {exc.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise GridError(path, "grid file", f"malformed TOML: {exc}") from None
    for key in data:
        if key not in _TOP_KEYS:
            raise GridError(path, key, f"unknown key (known: {', '.join(_TOP_KEYS)})")
    for key in ("base", "seeds", "pipelines"):
        if key not in data:
            raise GridError(path, key, "missing (required: base, seeds, pipelines)")
    for key in ("name", "description"):
        if not isinstance(data.get(key, ""), str):
            raise GridError(path, key, f"expected a string, got {data[key]!r}")
    name = data.get("name") or path.stem
    base_path = _resolve_base(path, data["base"])
    duration = data.get("duration_s")
    if duration is not None:
        duration = _number(path, "duration_s", duration, lo_open=True)
    seeds = _seeds(path, data["seeds"])
    pipelines = _pipelines(path, data["pipelines"])
    reference = data.get("reference")
    if reference is None:
        reference = "ekf:none" if "ekf:none" in pipelines else pipelines[0]
    elif reference not in pipelines:
        raise GridError(path, "reference", f"{reference!r} is not among the pipelines"
                        f" {list(pipelines)}")
    warmup = _number(path, "warmup_s", data.get("warmup_s", DEFAULT_WARMUP_S))
    grid, fixed = _grid_and_fixed(path, data)
    if duration is not None and ("duration_s" in dict(grid) or "duration_s" in fixed):
        raise GridError(path, "duration_s", "given both at the top level and in [grid]/[set]")
    return SweepSpec(path=path, name=name, description=data.get("description", ""),
                     base=data["base"], base_path=base_path, duration_s=duration, seeds=seeds,
                     pipelines=pipelines, reference=reference, warmup_s=warmup,
                     grid=tuple(grid), fixed=tuple(fixed.items()), text=text)


# ---- tasks -----------------------------------------------------------------------------------


def task_id(scenario: dict, pipelines, warmup_s: float) -> str:
    """Stable id of a task: SHA-256 (first 16 hex digits) of its resolved parameters.

    Parameters
    ----------
    scenario : dict
        :func:`fgnav.scenario.scenario_to_dict` of the validated scenario (types normalised
        by validation, so ``2`` and ``2.0`` give one id); ``description`` is left out.
    pipelines : sequence of str
    warmup_s : float

    Returns
    -------
    str
        16 lowercase hex digits.
    """
    canon = {"scenario": {k: v for k, v in scenario.items() if k != "description"},
             "pipelines": list(pipelines), "warmup_s": float(warmup_s)}
    blob = json.dumps(canon, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _point_error(spec: SweepSpec, point: dict, exc: ScenarioError) -> GridError:
    if exc.key in point:
        return GridError(spec.path, f"grid.{exc.key}", f"value {point[exc.key]!r}: {exc.reason}")
    if exc.key in dict(spec.fixed):
        return GridError(spec.path, f"set.{exc.key}", exc.reason)
    if exc.key == "duration_s" and spec.duration_s is not None:
        return GridError(spec.path, "duration_s", exc.reason)
    where = f" at grid point {point}" if point else ""
    return GridError(spec.path, exc.key, f"{exc.reason}{where}")


def expand_tasks(spec: SweepSpec) -> list[Task]:
    """Every grid point x seed as a :class:`Task` (points in grid order, seeds inner).

    Raises
    ------
    GridError
        A grid point's scenario is invalid (naming the grid key when the scenario error is
        about one), or not longer than the warm-up, or two points resolve to one scenario.
    """
    fixed = [f"{k}={_toml_value(v)}" for k, v in spec.fixed]
    tasks = []
    for point in spec.points():
        overrides = fixed + [f"{k}={_toml_value(v)}" for k, v in point.items()]
        for seed in spec.seeds:
            try:
                scn = load_scenario(spec.base_path, overrides, seed=seed,
                                    duration_s=spec.duration_s)
            except ScenarioError as exc:
                raise _point_error(spec, point, exc) from None
            if scn.duration_s <= spec.warmup_s:
                raise GridError(spec.path, "warmup_s", f"warm-up {spec.warmup_s:g} s leaves no"
                                f" evaluation epochs in a {scn.duration_s:g} s run")
            d = scenario_to_dict(scn)
            tasks.append(Task(task_id(d, spec.pipelines, spec.warmup_s), dict(point), seed, d,
                              spec.pipelines, spec.warmup_s))
    ids = [t.task_id for t in tasks]
    if len(set(ids)) != len(ids):
        raise GridError(spec.path, "grid", "two grid points resolve to the same scenario")
    return tasks


def default_out_dir(spec: SweepSpec) -> Path:
    """``results/sweep-<name>``: stable, so rerunning the same command resumes."""
    return Path("results") / f"sweep-{spec.name}"
