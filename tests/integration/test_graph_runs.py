"""GTSAM graphs on simulated data: noise-free exactness, outages, agreement with the EKF, failure
recovery, sliding windows and re-anchoring, and the regression pin against the EKF.
"""

from __future__ import annotations

import numpy as np
import pytest

from fgnav.config import EkfConfig
from fgnav.ekf import run_cooperative, run_wingmen
from fgnav.graph import keys as K
from fgnav.graph.solver import GraphConfig, run_graph
from fgnav.metrics import position_metrics
from fgnav.pipelines import RunContext, get
from fgnav.scenario import load_scenario
from fgnav.sim import simulate


class _FailOnce:
    """Back-end test double: the first update that adds x(0, k) raises as gtsam does on an
    indeterminant system; everything else goes to the real back-end."""

    def __init__(self, inner, k):
        self.inner, self.key, self.armed = inner, K.pose_key(0, k), True

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def update(self, graph, values, stamps):
        if self.armed and values.exists(self.key):
            self.armed = False
            raise RuntimeError("Indeterminant linear system detected near variable 7")
        return self.inner.update(graph, values, stamps)


@pytest.mark.parametrize("solver", ["isam2", "fixedlag", "sliding"])
def test_failure_rebuild_keeps_the_wingman_chains_anchored(solver):
    """A forced failure at 30 s, with NLOS-like gaps in two links around it (one spans the
    sliding window's anchor at 30 s, so a chain continues from a point older than the anchor's
    keyframe through the re-anchoring at 35 s): the rebuild
    (QR, fixed-lag: the lag window only) gives nearly the same host position as the run
    without failure. Before the fixed-lag rebuild restarted chains cut by its window, their
    points floated (1.6 m at the rebuild, 6.7 m later, measured)."""
    ds = simulate(load_scenario("quick", ["uwb.nlos_links=0"], duration_s=60.0, seed=3))
    ctx = RunContext(ds)
    r = ds.uwb_range_m.copy()
    r[0, (ds.t_uwb_s > 22) & (ds.t_uwb_s <= 25)] = np.nan
    r[1, (ds.t_uwb_s > 27) & (ds.t_uwb_s <= 32)] = np.nan  # spans the sliding anchor at 30 s
    cfg = GraphConfig(solver=solver, fixed_lag_s=5.0, window_s=10.0)
    ref = run_graph(ds, cfg, "host", wingmen=ctx.wingmen, ranges=r).causal[0]
    out = run_graph(ds, cfg, "host", wingmen=ctx.wingmen, ranges=r,
                    wrap_backend=lambda backend: _FailOnce(backend, 30))
    assert [f["kind"] for f in out.info["failures"]] == ["indeterminant"]
    d = np.linalg.norm(out.causal[0].ecef - ref.ecef, axis=-1)[ref.t >= 30.0]
    assert d[0] < 0.3 and d.max() < 1.5, (d[0], d.max())


@pytest.fixture(scope="module")
def realistic_ds():
    """`quick` with realistic GNSS errors, 4 wingmen, host on 1 satellite, LOS, 60 s."""
    return simulate(load_scenario("quick", ["uwb.nlos_links=0", "gnss.error_model=realistic",
                                            "gnss.host_visible=1", "swarm.wingmen=4"],
                                  duration_s=60.0, seed=2))


def test_wingmen_sharing_corrections_enter_the_host_graph(realistic_ds):
    """With error states in the wingmen's filters and the graph, every wingman point is
    conditioned on the graph's corrections and every wingman adds its error information at
    every GNSS keyframe; with ``wingman_corrections = false``, or wingmen without error
    states, neither; the graph then has correction variables for the host's one satellite
    only, and the wingmen's learnt corrections move the host."""
    ds = realistic_ds
    wing = run_wingmen(ds, EkfConfig(gnss_error_states=True))
    assert all(w.corrections is not None for w in wing)
    cfg = GraphConfig(gnss_error_states=True)
    on = run_graph(ds, cfg, "host", wingmen=wing, ranges=ds.uwb_range_m)
    n_kf = on.info["keyframes"]
    assert on.info["wingman_points_conditioned"] == 4 * n_kf
    assert on.info["wingman_correction_factors"] == 4 * n_kf
    offs = [run_graph(ds, c, "host", wingmen=wingmen, ranges=ds.uwb_range_m)
            for wingmen, c in ((wing, GraphConfig(gnss_error_states=True,
                                                  wingman_corrections=False)),
                               (run_wingmen(ds), cfg))]
    for off in offs:
        assert off.info["wingman_points_conditioned"] == 0
        assert off.info["wingman_correction_factors"] == 0
    # the same wingmen's solutions taken as independent chains: another host estimate
    d = np.linalg.norm(on.causal[0].ecef - offs[0].causal[0].ecef, axis=-1)
    assert d[-1] > 0.1  # 10 cm
    # the default fuses the wingmen's information by covariance intersection (weights 1 / 4);
    # counting each in full gives more information on the corrections, so a smaller host
    # covariance at every keyframe after the first
    full = run_graph(ds, GraphConfig(gnss_error_states=True, wingman_information="full"),
                     "host", wingmen=wing, ranges=ds.uwb_range_m)
    assert full.info["wingman_correction_factors"] == 4 * n_kf

    def trace(sol):
        return np.trace(sol.cov_ecef, axis1=1, axis2=2)[1:]

    assert np.all(trace(full.causal[0]) < trace(on.causal[0]))


@pytest.mark.parametrize("solver", ["fixedlag", "sliding"])
def test_failure_rebuild_restarts_conditioned_wingman_chains(solver, realistic_ds):
    """The rebuild after a forced failure at 30 s (fixed lag 5 s, window 10 s) with wingman
    points conditioned on corrections and a 4 s range gap before it, which the fixed-lag
    window cuts. The host sees one satellite, so its position rests on the wingmen's
    corrections: a rebuild that kept only the increments of their information inside its
    window moved the host by up to 17.9 m (measured). With what they knew before the window
    it stays within 1.5 sigma of the run without failure and no more certain than it.
    The wingmen's information is counted in full here: the carried information is the same
    under either fusion, and with covariance intersection this one-satellite host is so weakly
    tied that the two runs differ more by iSAM2's relinearisation schedule than by the
    rebuild (docs/graph.md, "Wingmen that share their corrections")."""
    ds = realistic_ds
    wing = run_wingmen(ds, EkfConfig(gnss_error_states=True))
    r = ds.uwb_range_m.copy()
    r[0, (ds.t_uwb_s > 21) & (ds.t_uwb_s <= 25)] = np.nan
    cfg = GraphConfig(solver=solver, fixed_lag_s=5.0, window_s=10.0, gnss_error_states=True,
                      wingman_information="full")
    ref = run_graph(ds, cfg, "host", wingmen=wing, ranges=r).causal[0]
    out = run_graph(ds, cfg, "host", wingmen=wing, ranges=r,
                    wrap_backend=lambda backend: _FailOnce(backend, 30))
    assert [f["kind"] for f in out.info["failures"]] == ["indeterminant"]
    assert out.info["wingman_points_conditioned"] > 0
    after = ref.t >= 30.0
    d = np.linalg.norm(out.causal[0].ecef - ref.ecef, axis=-1)[after]
    sd = np.sqrt(np.trace(out.causal[0].cov_ecef, axis1=1, axis2=2))[after]
    sd_ref = np.sqrt(np.trace(ref.cov_ecef, axis1=1, axis2=2))[after]
    assert np.all(d < 1.5 * sd), np.max(d / sd)
    assert np.all(sd > 0.95 * sd_ref)


@pytest.mark.parametrize("hz", [0.5, 4.0])
def test_keyframe_rate_must_fit_gnss_and_uwb(hz, quick_ds):
    ctx = RunContext(quick_ds)
    with pytest.raises(ValueError, match="keyframe_hz"):
        run_graph(quick_ds, GraphConfig(keyframe_hz=hz), "host", wingmen=ctx.wingmen,
                  ranges=quick_ds.uwb_range_m)


@pytest.mark.parametrize("bias_model", ["random-walk", "gauss-markov"])
def test_noise_free_graph_reproduces_truth(noise_free_ds, bias_model):
    ds = noise_free_ds
    ctx = RunContext(ds)
    ranges = ds.uwb_range_m
    out = run_graph(ds, GraphConfig(imu_bias_model=bias_model), "host", wingmen=ctx.wingmen,
                    ranges=ranges)
    for sol in (out.causal[0], out.smoothed[0]):
        m = position_metrics(sol, ds, warmup_s=0.0)
        assert m.rmse_3d_m < 1e-3, m  # 1 mm: noise-free sensors, exact models


def test_zero_satellites_for_30s_continues():
    ds = simulate(load_scenario("quick", ["gnss.outage_start_s=50", "gnss.outage_duration_s=30",
                                          "uwb.nlos_links=0"], duration_s=120.0))
    out = run_graph(ds, GraphConfig(), "host")
    sol = out.causal[0]
    k = np.rint(sol.t / ds.dt_imu).astype(int)
    err = np.linalg.norm(sol.ecef - ds.truth.ecef_m[0, k], axis=-1)
    assert np.all(np.isfinite(err))
    during = err[(sol.t >= 50) & (sol.t < 80)]
    after = err[sol.t >= 110]
    assert during.max() < 200.0  # coasting on the IMU for 30 s
    assert after.max() < 5.0  # back on GNSS


def test_host_graph_agrees_with_ekf_one_wingman_los():
    """Same information, same answer: one wingman, LOS ranges, keyframes at the UWB rate."""
    scn = load_scenario("quick", ["swarm.wingmen=1", "uwb.nlos_links=0", "gnss.host_visible=3",
                                  "graph.keyframe_hz=10"], duration_s=120.0, seed=4)
    ds = simulate(scn)
    cfg = scn.estimators  # [ekf] as in the scenario, [graph] with keyframes at 10 Hz
    wingmen = run_wingmen(ds, cfg.ekf)
    ekf = run_cooperative(ds, wingmen, cfg.ekf)
    g = get("isam2:none").run(RunContext(ds, cfg))[0].host
    t = ds.t_gnss_s[ds.t_gnss_s >= 60]
    d = np.linalg.norm(g.ecef[g.at(t)] - ekf.ecef[ekf.at(t)], axis=-1)
    e_ekf = position_metrics(ekf, ds).rmse_3d_m
    e_g = position_metrics(g, ds).rmse_3d_m
    # The two causal estimates differ by far less than either's error (linearisation and the
    # Doppler/clock formulation differ; the information is the same).
    assert np.sqrt(np.mean(d**2)) < 0.5 * e_ekf, (np.sqrt(np.mean(d**2)), e_ekf, e_g)
    assert e_g == pytest.approx(e_ekf, rel=0.5)


@pytest.mark.parametrize("solver", ["isam2", "sliding"])
def test_indeterminant_system_is_caught_and_recovered(solver):
    """With the implicit-drift clock at its exact sigma, Cholesky meets an indeterminant system
    (measured at the third keyframe); the run records it, rebuilds with QR, and finishes
    accurately -- the sliding window's re-anchorings included (they go on with QR)."""
    ds = simulate(load_scenario("quick", ["uwb.nlos_links=0"], duration_s=70.0))
    out = run_graph(ds, GraphConfig(solver=solver, window_s=10.0, fixed_lag_s=5.0,
                                    clock_model="second-difference", clock_sd_floor_s=0.0,
                                    factorization="CHOLESKY"), "host")
    if solver == "sliding":
        assert out.info["reanchors"] == 6  # anchors at 10, ..., 60 s, each used 5 s later
    fails = out.info["failures"]
    assert fails and fails[0]["kind"] == "indeterminant"
    assert fails[0]["key"].startswith(("b[", "c[", "x[", "v["))
    assert "t_s" in fails[0] and fails[0]["recovery"].startswith("rebuild")
    assert position_metrics(out.causal[0], ds, warmup_s=10.0).rmse_3d_m < 2.0


# Seed 1 runs in the default suite; the three-seed pin (one realisation can decide at this
# length) runs with -m slow.
@pytest.mark.parametrize("seed", [1, pytest.param(2, marks=pytest.mark.slow),
                                  pytest.param(3, marks=pytest.mark.slow)])
def test_regression_best_graph_beats_thesis_ekf_on_quick(seed):
    """The pin users run: on quick.toml the best graph pipeline (iSAM2, causal, on the ranges the
    ch. 5 detector did not flag) beats every thesis EKF pipeline, causal against causal.

    Over 300 s (240 s scored after the warm-up), not quick's 120 s: 60 s scored hold about one
    wingman-error correlation time, and one realisation then decides. Measured with the error
    chain bridging NLOS gaps: seed 1 scores 0.425 m on 120 s against ekf:detect 0.367 m (0.358 m
    with chains restarted at every gap), while on 300 s it is 0.270 m against 0.364 m (restarted
    chains 0.289 m), and on 600 s 0.250 m against 0.308 m."""
    ds = simulate(load_scenario("quick", seed=seed, duration_s=300.0))
    ctx = RunContext(ds)
    rmse = {}
    for name in ("ekf:none", "ekf:detect", "ekf:irwgh", "isam2:flag"):
        rmse[name] = position_metrics(get(name).run(ctx)[0].host, ctx.ds).rmse_3d_m
    best_ekf = min(rmse["ekf:none"], rmse["ekf:detect"], rmse["ekf:irwgh"])
    assert rmse["isam2:flag"] < best_ekf, rmse


def test_batch_gnc_runs_and_rejects_nlos():
    """GNC (batch) on raw ranges: the graph holds non-noise-model clock factors, which GNC must
    be told to accept; the result is far below the raw-range EKF's error."""
    ds = simulate(load_scenario("quick", duration_s=90.0))
    ctx = RunContext(ds)
    gnc = get("batch:gnc").run(ctx)
    assert [r.mode for r in gnc] == ["smoothed"]
    raw = position_metrics(get("ekf:none").run(ctx)[0].host, ctx.ds).rmse_3d_m
    assert position_metrics(gnc[0].host, ctx.ds).rmse_3d_m < 0.1 * raw


@pytest.fixture(scope="module")
def quick_ds():
    return simulate(load_scenario("quick", duration_s=90.0, seed=3))


def test_gaussian_ranges_merge_into_one_factor_per_link_and_keyframe(quick_ds):
    """Cleaned (Gaussian) ranges: the samples of one link at one keyframe become one factor,
    and the solution is that of one factor per sample (a Huber kernel 1e6 sigmas wide keeps
    them separate and is Gaussian)."""
    ds = quick_ds
    ctx = RunContext(ds)
    ranges = np.where(ds.truth.uwb_nlos, np.nan, ds.uwb_range_m)
    # Relinearising every update makes iSAM2 independent of how the cost is split into
    # factors (with the default threshold its relinearisation decisions differ by ~1 cm).
    tight = dict(relinearize_threshold=0.01, relinearize_skip=1)
    merged = run_graph(ds, GraphConfig(**tight), "host", wingmen=ctx.wingmen, ranges=ranges)
    single = run_graph(ds, GraphConfig(kernel="huber", kernel_width=1e6, **tight), "host",
                       wingmen=ctx.wingmen, ranges=ranges)
    assert merged.info["uwb_samples"] == single.info["uwb_samples"] > 0
    n_uwb_single = single.info["factors"] - merged.info["factors"]
    assert n_uwb_single > 0.8 * single.info["uwb_samples"]  # ~9 of 10 samples merged away
    for a, b in ((merged.causal[0], single.causal[0]), (merged.smoothed[0], single.smoothed[0])):
        assert np.max(np.linalg.norm(a.ecef - b.ecef, axis=-1)) < 1e-3


# The swarm case (10 UAVs, every update relinearised, twice) is the longest graph test; the host
# case checks the same following of the full iSAM2, and the swarm's re-anchoring is checked by
# test_reanchoring_keeps_estimate_and_covariance[swarm-drift].
@pytest.mark.parametrize("mode", ["host", pytest.param("swarm", marks=pytest.mark.slow)])
def test_sliding_window_isam2_follows_full_isam2(quick_ds, mode):
    """The sliding-window iSAM2 re-anchored on marginal priors (window 20 s, lag 5 s) follows
    the causal solution of the full-history iSAM2. Both relinearise every update here (with the
    default threshold the full history keeps stale linearisation points, which each
    re-anchoring refreshes: a difference of the full iSAM2, not of the marginals). What is
    left is the linearisation point each marginal freezes: measured, 1-4 cm on the host, and
    up to 0.25 m on one wingman whose first marginal (20 s) froze a not yet converged state,
    until the next re-anchoring (45 s); per UAV the RMSE stays within 6 %."""
    ds = quick_ds
    ctx = RunContext(ds)
    ranges = np.where(ds.truth.uwb_nlos, np.nan, ds.uwb_range_m)
    wingmen = ctx.wingmen if mode == "host" else None
    tight = dict(relinearize_threshold=0.01, relinearize_skip=1)
    full = run_graph(ds, GraphConfig(**tight), mode, wingmen=wingmen, ranges=ranges)
    slid = run_graph(ds, GraphConfig(solver="sliding", window_s=20.0, fixed_lag_s=5.0, **tight),
                     mode, wingmen=wingmen, ranges=ranges)
    assert slid.info["reanchors"] == 4 and not slid.info["failures"]
    assert slid.smoothed is None
    e_full, e_slid, diff = [], [], []
    for a, b in zip(full.causal, slid.causal, strict=True):
        sel = a.t >= 30.0
        d = np.linalg.norm(a.ecef[sel] - b.ecef[sel], axis=-1)
        diff.append(np.sqrt(np.mean(d**2)))
        e_full.append(position_metrics(a, ds, warmup_s=30.0).rmse_3d_m)
        e_slid.append(position_metrics(b, ds, warmup_s=30.0).rmse_3d_m)
        assert np.all(np.isfinite(b.cov_ecef[5:]))
    assert diff[0] < 0.15 * e_full[0], (diff[0], e_full[0])  # the host
    assert np.allclose(e_slid, e_full, rtol=0.1), (e_slid, e_full)
    assert np.mean(e_slid) == pytest.approx(np.mean(e_full), rel=0.05)


@pytest.mark.parametrize(("mode", "clock_model"), [
    ("host", "drift"), ("host", "second-difference"), ("swarm", "drift")])
def test_reanchoring_keeps_estimate_and_covariance(mode, clock_model):
    """Near-linear case (noise-free IMU, small sensor noise, exact initial state, relinearised
    every update, no wildfire threshold: the default 0.01 leaves ~1 cm unpropagated): a
    re-anchoring replaces the history by its marginal, so the newest estimate
    and the joint covariance of the newest pose and clock keys must not change. A boundary key
    left out grows the covariance, information counted twice shrinks it. (The swarm with the
    former second-difference clock keeps its covariances too, but its newest positions move by
    up to 1.7 cm at a re-anchoring, measured and not explained; that model is not the
    default.)"""
    ds = simulate(load_scenario("quick", [
        "imu.noise_free=true", "gnss.pr_sigma_m=0.3", "gnss.prr_sigma_mps=0.01",
        "init.pos_sd_m=0.01", "init.vel_sd_mps=0.001", "init.att_sd_deg=[0.001, 0.001, 0.001]",
        "uwb.nlos_links=0"], duration_s=40.0, seed=2))
    ctx = RunContext(ds)
    uavs = [0] if mode == "host" else list(range(ds.n_uavs))
    checks = []

    class Watch:
        """Reads the newest estimate and covariance around every re-anchoring."""

        def __init__(self, inner):
            self.inner = inner

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def after_update(self, k, t_k, boundary):
            keys = [K.pose_key(u, k) for u in uavs] + [K.clock_key(u, k) for u in uavs]
            if clock_model == "drift":
                keys += [K.clock_back_key(u, k) for u in uavs]

            def state():
                pos = [self.inner.pose(K.pose_key(u, k)).translation() for u in uavs]
                return np.array(pos), self.inner.joint_covariance(keys)

            before = state()
            moved = self.inner.after_update(k, t_k, boundary)
            if moved:
                checks.append((before, state()))
            return moved

    out = run_graph(ds, GraphConfig(solver="sliding", window_s=10.0, fixed_lag_s=5.0,
                                    clock_model=clock_model, relinearize_threshold=0.01,
                                    relinearize_skip=1, wildfire=1e-6), mode,
                    wingmen=ctx.wingmen if mode == "host" else None,
                    ranges=ds.uwb_range_m, wrap_backend=Watch)
    assert out.info["reanchors"] == 3
    assert len(checks) == 3
    for (p0, c0), (p1, c1) in checks:
        assert np.max(np.linalg.norm(p1 - p0, axis=-1)) < 1e-3
        sd0, sd1 = np.sqrt(np.diag(c0)), np.sqrt(np.diag(c1))
        assert np.max(np.abs(sd1 / sd0 - 1.0)) < 5e-3, np.max(np.abs(sd1 / sd0 - 1.0))
