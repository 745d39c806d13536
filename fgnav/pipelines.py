"""The pipeline registry: ``estimator:nlos`` names, each run on one shared :class:`Dataset`.

A pipeline pairs an estimator (``tc`` host tightly coupled only, ``ekf`` the thesis'
cooperative EKF, graph estimators added by :mod:`fgnav.graph`) with an NLOS handling
(``none`` raw ranges, ``oracle`` true NLOS samples dropped — a bound, the only handling that
reads truth — ``detect`` thesis ch. 5, ``rwgh`` / ``irwgh`` thesis ch. 6, robust kernels in
the graph). :class:`RunContext` caches what pipelines share, so the wingmen's filters run once
per dataset whatever the number of host pipelines.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from fgnav import geodesy
from fgnav.dataset import Dataset
from fgnav.metrics import (
    DEFAULT_WARMUP_S,
    detection_scores,
    position_metrics,
)
from fgnav.solution import Solution

__all__ = ["PipelineSpec", "PipelineResult", "RunContext", "REGISTRY", "register", "get",
           "resolve_names", "DEFAULT_PIPELINES", "NlosRecord"]


@dataclass(frozen=True)
class PipelineResult:
    """One row of the report: a pipeline's host solution (and optionally every UAV's)."""

    name: str
    estimator: str
    nlos: str
    mode: str
    host: Solution
    uavs: list[Solution] | None
    runtime_s: float
    reads_truth: bool = False
    extras: dict = field(default_factory=dict)


@dataclass(frozen=True)
class PipelineSpec:
    """A registered pipeline. ``run(ctx)`` returns one result per mode it produces."""

    name: str
    estimator: str
    nlos: str
    description: str
    run: Callable[[RunContext], list[PipelineResult]]
    reads_truth: bool = False


REGISTRY: dict[str, PipelineSpec] = {}

DEFAULT_PIPELINES = ["tc:none", "ekf:none", "ekf:detect", "ekf:irwgh", "ekf:oracle"]
"""Pipelines of ``fgnav run`` without ``--pipelines`` (graph pipelines are appended by
:mod:`fgnav.graph.pipelines` when it registers)."""


def register(spec: PipelineSpec) -> PipelineSpec:
    if spec.name in REGISTRY:
        raise ValueError(f"pipeline {spec.name!r} registered twice")
    REGISTRY[spec.name] = spec
    return spec


def _load_plugins() -> None:
    """Import the modules that register pipelines beyond the EKF ones."""
    import importlib.util

    if importlib.util.find_spec("fgnav.graph.pipelines") is not None:
        import fgnav.graph.pipelines  # noqa: F401


def get(name: str) -> PipelineSpec:
    _load_plugins()
    if name not in REGISTRY:
        from fgnav.scenario import ScenarioError

        known = ", ".join(REGISTRY)
        raise ScenarioError("pipelines", f"unknown pipeline {name!r} (known: {known})")
    return REGISTRY[name]


def resolve_names(arg: str | None) -> list[str]:
    """``--pipelines`` value -> list of names (None: the default set; 'all': every one)."""
    _load_plugins()
    if arg is None:
        return [n for n in DEFAULT_PIPELINES if n in REGISTRY]
    if arg.strip() == "all":
        return list(REGISTRY)
    names = [n.strip() for n in arg.split(",") if n.strip()]
    for n in names:
        get(n)
    if not names:
        from fgnav.scenario import ScenarioError

        raise ScenarioError("pipelines", "empty pipeline list")
    return list(dict.fromkeys(names))


# ---- shared state ----------------------------------------------------------------------------


@dataclass
class NlosRecord:
    """What an EKF NLOS processor did at every UWB epoch (W, M arrays)."""

    ranges_used: np.ndarray  # ranges handed to the filter [m], NaN where dropped
    extra_var: np.ndarray  # extra variance added to R [m^2]
    flags: np.ndarray  # bool, link judged NLOS
    solves: np.ndarray | None = None  # (M,) RWGH subset solves per epoch


class RunContext:
    """Caches shared by the pipelines run on one dataset (wingmen filters, NLOS records)."""

    def __init__(self, ds: Dataset, warmup_s: float = DEFAULT_WARMUP_S, ekf_cfg=None):
        from fgnav.ekf import EkfConfig

        self.ds = ds
        self.warmup_s = warmup_s
        self.ekf_cfg = ekf_cfg or EkfConfig()
        self._wingmen: list[Solution] | None = None
        self.wingmen_runtime_s = 0.0
        self._host_tc: Solution | None = None
        self.nlos_records: dict[str, NlosRecord] = {}
        self.host_solutions: dict[str, Solution] = {}

    @property
    def wingmen(self) -> list[Solution]:
        """The wingmen's own tightly coupled EKF solutions at the UWB epochs (run once)."""
        if self._wingmen is None:
            from fgnav.ekf import run_wingmen

            t0 = time.perf_counter()
            self._wingmen = run_wingmen(self.ds, self.ekf_cfg)
            self.wingmen_runtime_s = time.perf_counter() - t0
        return self._wingmen

    def metrics(self, sol: Solution) -> dict:
        return position_metrics(sol, self.ds, self.warmup_s).as_dict()


# ---- EKF pipelines ---------------------------------------------------------------------------


def _ekf_result(ctx: RunContext, name: str, nlos: str, host: Solution, t_s: float,
                reads_truth=False, extras=None) -> list[PipelineResult]:
    ctx.host_solutions[name] = host
    uavs = [host] + list(ctx.wingmen) if ctx._wingmen is not None else [host]
    return [PipelineResult(name=name, estimator=name.split(":")[0], nlos=nlos, mode="causal",
                           host=host, uavs=uavs, runtime_s=t_s, reads_truth=reads_truth,
                           extras=extras or {})]


def _run_tc(ctx: RunContext) -> list[PipelineResult]:
    from fgnav.ekf import run_tc

    t0 = time.perf_counter()
    host = run_tc(ctx.ds, 0, ctx.ekf_cfg)
    return _ekf_result(ctx, "tc:none", "none", host, time.perf_counter() - t0)


def _run_ekf(nlos: str) -> Callable[[RunContext], list[PipelineResult]]:
    def run(ctx: RunContext) -> list[PipelineResult]:
        from fgnav.ekf import run_cooperative

        ds = ctx.ds
        wingmen = ctx.wingmen
        t0 = time.perf_counter()
        ranges = None
        proc = None
        if nlos == "oracle":
            ranges = np.where(ds.uwb_nlos, np.nan, ds.uwb_range)  # the bound: reads truth
        elif nlos != "none":
            proc = make_processor(nlos, ds)
        host = run_cooperative(ds, wingmen, ctx.ekf_cfg, proc, ranges=ranges)
        runtime = time.perf_counter() - t0
        extras = {}
        if proc is not None:
            rec = proc.record
            ctx.nlos_records[nlos] = rec
            extras = nlos_extras(ds, rec, nlos)
        return _ekf_result(ctx, f"ekf:{nlos}", nlos, host, runtime, nlos == "oracle", extras)

    return run


def nlos_extras(ds: Dataset, rec: NlosRecord, nlos: str) -> dict:
    """Report keys of an NLOS processing: detection scores against the true mask, RMSE of the
    distances fed to the filter against the TRUE distance (DESIGN item 8), RWGH solve counts."""
    out: dict = {}
    out["nlos_detection"] = detection_scores(rec.flags, ds.uwb_nlos, ds.t_uwb).as_dict()
    used = rec.ranges_used
    err = used - ds.truth_range
    per = {}
    for w in range(ds.n_wingmen):
        ok = np.isfinite(err[w])
        nl = ok & ds.uwb_nlos[w]
        per[str(w + 1)] = {
            "all": float(np.sqrt(np.mean(err[w, ok] ** 2))) if ok.any() else None,
            "nlos_samples": float(np.sqrt(np.mean(err[w, nl] ** 2))) if nl.any() else None,
        }
    ok = np.isfinite(err)
    out["distance_rmse_m"] = {
        "reference": "true distance",
        "per_wingman": per,
        "thesis_wingmen_1_5_9": {k: per[k]["all"] for k in ("1", "5", "9") if k in per},
        "all": float(np.sqrt(np.mean(err[ok] ** 2))) if ok.any() else None,
        "nlos_samples": float(np.sqrt(np.mean(err[ok & ds.uwb_nlos] ** 2)))
        if (ok & ds.uwb_nlos).any() else None,
        "raw_nlos_samples": float(np.sqrt(np.mean((ds.uwb_range - ds.truth_range)[ds.uwb_nlos]
                                                  ** 2))) if ds.uwb_nlos.any() else None,
    }
    if rec.solves is not None:
        s = rec.solves[rec.solves > 0]
        out["rwgh_solves_per_epoch"] = {
            "mean": float(np.mean(s)) if s.size else 0.0,
            "max": int(np.max(s)) if s.size else 0,
            "epochs": int(s.size),
        }
    return out


# ---- NLOS range processors for the cooperative EKF -------------------------------------------


class _Processor:
    """Base: records, per epoch, the ranges handed to the filter and the NLOS flags."""

    def __init__(self, ds: Dataset):
        W, M = ds.n_wingmen, ds.t_uwb.size
        self.record = NlosRecord(
            ranges_used=np.full((W, M), np.nan),
            extra_var=np.zeros((W, M)),
            flags=np.zeros((W, M), dtype=bool),
        )
        self.__name__ = type(self).__name__

    def _store(self, m, use, extra, flags):
        self.record.ranges_used[:, m] = use
        self.record.extra_var[:, m] = extra
        self.record.flags[:, m] = flags
        return use, extra


class DetectCompensate(_Processor):
    """Thesis ch. 5: identify NLOS links, replace their ranges by D_real (sec. 5.2).

    D_INS is the distance between the host's INS prediction and the wingman's shared position
    at t; D_simu the distance from the host's previous cooperative posterior, moved to t with
    its velocity (constant-velocity prediction), to the wingman's shared position. The
    reconstructed range is a function of the host's own prediction, so it is given the
    prediction's variance along the line of sight (``e^T P_host e``) on top of R: otherwise the
    filter would count its own prediction as a new measurement.
    """

    def __init__(self, ds: Dataset, cfg=None):
        from fgnav.nlos.detect import DetectorConfig, NlosDetector

        super().__init__(ds)
        cfg = cfg or DetectorConfig(sigma_uwb_m=ds.scenario.uwb.sigma_m)
        self.det = NlosDetector(ds.n_wingmen, cfg)

    def __call__(self, ctx):
        from fgnav.nlos.detect import compensate

        d = ctx.host_ecef_pred_m[None, :] - ctx.wing_ecef_m
        d_ins = np.linalg.norm(d, axis=-1)
        e = d / d_ins[:, None]
        var_pred = np.einsum("wi,ij,wj->w", e, ctx.host_cov_ecef_pred_m2, e)
        var_wing = np.einsum("wi,wij,wj->w", e, ctx.wing_cov_ecef_m2, e)
        flags = self.det.update(ctx.t_s, ctx.ranges_m, d_ins, np.sqrt(var_pred + var_wing))
        use = np.array(ctx.ranges_m, dtype=float)
        extra = np.zeros(use.shape)
        if flags.any():
            if np.isfinite(ctx.host_prev_t_s):
                dt = ctx.t_s - ctx.host_prev_t_s
                lla_prev = geodesy.ecef_to_lla(ctx.host_prev_ecef_m)
                v_e = geodesy.R_en_from_lla(lla_prev) @ ctx.host_prev_vel_enu_mps
                host_simu = ctx.host_prev_ecef_m + v_e * dt
            else:
                host_simu = ctx.host_ecef_pred_m
            d_simu = np.linalg.norm(host_simu[None, :] - ctx.wing_ecef_m, axis=-1)
            d_real = compensate(d_ins, d_simu, ctx.n_sats)
            use[flags] = d_real[flags]
            extra[flags] = var_pred[flags]
        return self._store(ctx.m, use, extra, flags)


class Rwgh(_Processor):
    """Thesis ch. 6: (improved) residual weighting over wingman subsets; the corrected
    distances ``||X_hat - P_i||`` replace the measured ranges (sec. 6.4).

    The RWGH fix is seeded by the host's INS prediction (prior, only to pick the right root and
    seed Gauss-Newton). A link is flagged NLOS when its measured range exceeds the corrected
    one by more than 4 sigma_UWB + 1 m (for the detection scores; the filter gets the corrected
    distance of every link, as in the thesis), with the variance of :meth:`fix_variance`.
    """

    def __init__(self, ds: Dataset, improved: bool, exponent: float = 10.0,
                 min_subset: int = 4):
        super().__init__(ds)
        self.improved = improved
        self.exponent = exponent
        self.min_subset = min_subset
        self.record.solves = np.zeros(ds.t_uwb.size, dtype=np.int64)
        self.sigma = ds.scenario.uwb.sigma_m
        self.n_rejected = 0

    def __call__(self, ctx):
        from fgnav.nlos import trilateration as _tri

        improved_rwgh, rwgh = _tri.improved_rwgh, _tri.rwgh

        ranges = np.asarray(ctx.ranges_m, dtype=float)
        if np.isfinite(ranges).sum() < max(self.min_subset, 4):
            return self._store(ctx.m, ranges, np.zeros(ranges.shape),
                               np.zeros(ranges.shape, dtype=bool))
        # The prior (host INS prediction) seeds the subset solves and gates subsets whose fix
        # lies far from it; its sigma gets a 1 m floor because the cooperative filter's own
        # covariance is optimistic (NEES well above 3 with time-correlated wingman errors).
        prior_sd = max(float(np.sqrt(np.trace(ctx.host_cov_ecef_pred_m2) / 3.0)), 1.0)
        try:
            if self.improved:
                res = improved_rwgh(ctx.wing_ecef_m, ranges, prior=ctx.host_ecef_pred_m,
                                    prior_sigma=prior_sd, exponent=self.exponent,
                                    min_subset=self.min_subset)
            else:
                res = rwgh(ctx.wing_ecef_m, ranges, prior=ctx.host_ecef_pred_m,
                           prior_sigma=prior_sd, min_subset=self.min_subset)
        except ValueError:
            res = None
        if res is None or res.fallback is not None:
            # Degenerate geometry, or no subset consistent with the prediction (e.g. 7 of 9
            # links NLOS): no trustworthy fix, so this epoch's ranges are all dropped.
            if res is not None:
                self.record.solves[ctx.m] = res.n_solves
            self.n_rejected += 1
            nan = np.full(ranges.shape, np.nan)
            return self._store(ctx.m, nan, np.zeros(ranges.shape),
                               np.isfinite(ranges))
        self.record.solves[ctx.m] = res.n_solves
        corrected = np.asarray(res.corrected_ranges, dtype=float)
        flags = np.isfinite(ranges) & (ranges - corrected > 4.0 * self.sigma + 1.0)
        return self._store(ctx.m, corrected, np.full(ranges.shape, self.fix_variance(res)),
                           flags)

    def fix_variance(self, res) -> float:
        """Variance [m^2] given to each corrected distance (a departure from the thesis).

        The n corrected distances are n views of one fix X_hat, so they share its error: each
        gets n (R_bar + (sigma_UWB GDOP)^2), with R_bar and GDOP the weight-averaged subset
        residual [m^2] and GDOP. With sigma_UWB alone (the thesis) the EKF's NEES is ~7 and
        the graph, which keeps every sample, follows the fix's error (measured, thesis_8sats
        seed 2, 600 s: EKF 0.722 -> 0.662 m, iSAM2 1.148 -> 0.694 m with this variance).
        """
        w, R, g = res.weights, res.subset_residuals, res.subset_gdop
        ok = np.isfinite(R) & np.isfinite(g) & (w > 0)
        if not ok.any():
            return 0.0
        r_bar = float(np.sum(w[ok] * R[ok]) / np.sum(w[ok]))
        gdop = float(np.sum(w[ok] * g[ok]) / np.sum(w[ok]))
        n = int(np.count_nonzero(res.valid))
        return n * (r_bar + (self.sigma * gdop) ** 2)


def make_processor(nlos: str, ds: Dataset):
    """The range processor of an NLOS handling name for the cooperative EKF, with the
    scenario's ``[nlos]`` settings."""
    from fgnav.nlos.detect import DetectorConfig

    c = ds.scenario.nlos
    if nlos == "detect":
        return DetectCompensate(ds, DetectorConfig(
            v_max_mps=c.v_max_mps, sigma_uwb_m=ds.scenario.uwb.sigma_m,
            sigma_ins_m=c.sigma_ins_m, std_window=c.std_window, std_factor=c.std_factor,
            max_hold_s=c.max_hold_s))
    if nlos in ("rwgh", "irwgh"):
        return Rwgh(ds, improved=nlos == "irwgh", exponent=c.rwgh_exponent,
                    min_subset=c.rwgh_min_subset)
    raise ValueError(f"no EKF range processor for NLOS handling {nlos!r}")


register(PipelineSpec("tc:none", "tc", "none", "host tightly coupled GNSS/INS only, no UWB",
                      _run_tc))
register(PipelineSpec("ekf:none", "ekf", "none",
                      "cooperative EKF (thesis ch. 4), raw UWB ranges", _run_ekf("none")))
register(PipelineSpec("ekf:oracle", "ekf", "oracle",
                      "cooperative EKF, true NLOS samples dropped (BOUND: reads the true mask)",
                      _run_ekf("oracle"), reads_truth=True))
register(PipelineSpec("ekf:detect", "ekf", "detect",
                      "cooperative EKF + NLOS identification and compensation (thesis ch. 5)",
                      _run_ekf("detect")))
register(PipelineSpec("ekf:rwgh", "ekf", "rwgh",
                      "cooperative EKF + classic RWGH corrected distances (thesis 6.2)",
                      _run_ekf("rwgh")))
register(PipelineSpec("ekf:irwgh", "ekf", "irwgh",
                      "cooperative EKF + improved minimum-residual RWGH (thesis 6.3)",
                      _run_ekf("irwgh")))


def exponent_sweep(ctx: RunContext, exponents=(2, 4, 6, 8, 10)) -> list[dict]:
    """Thesis Table 6.1: ``ekf:irwgh`` host RMSE for each weight exponent p (same dataset)."""
    from fgnav.ekf import run_cooperative

    rows = []
    for p in exponents:
        t0 = time.perf_counter()
        proc = Rwgh(ctx.ds, improved=True, exponent=float(p))
        host = run_cooperative(ctx.ds, ctx.wingmen, ctx.ekf_cfg, proc)
        m = ctx.metrics(host)
        rows.append({"exponent": p, "rmse_3d_m": m["rmse_3d_m"], "rmse_ecef_m": m["rmse_ecef_m"],
                     "runtime_s": time.perf_counter() - t0})
    return rows


def run_pipelines(ctx: RunContext, names: list[str], progress=None) -> list[PipelineResult]:
    """Run the named pipelines on ``ctx.ds`` in order; returns every result row."""
    out = []
    for name in names:
        spec = get(name)
        if progress:
            progress(name)
        out.extend(spec.run(ctx))
    return out
