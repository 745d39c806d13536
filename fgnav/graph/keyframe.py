"""The factors and initial guesses of one keyframe, composed from the factor builders
(:mod:`.factors_imu`, :mod:`.factors_gnss`, :mod:`.factors_uwb`).

Per UAV u at keyframe k: the initial priors (k = 0) or the IMU factor from k-1, the clock
factors, then the GNSS factors; then the UWB factors of every link; the clock and bias
transition factors last, linearised at the stored initial guesses.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from fgnav.graph import factors_gnss as FG
from fgnav.graph import factors_gnss_error as FGE
from fgnav.graph import factors_imu as FI
from fgnav.graph import factors_uwb as FU
from fgnav.graph import keys as K
from fgnav.graph import model
from fgnav.graph.config import GraphConfig
from fgnav.graph.settings import GraphSensorSettings
from fgnav.graph.store import FactorStore
from fgnav.measurements import Dataset
from fgnav.solution import Solution

__all__ = ["KeyframeLayout", "KeyframeBuilder"]


class KeyframeLayout:
    """Keyframe times of a dataset and the GNSS and UWB epochs on them.

    Attributes
    ----------
    kf_idx : ndarray (K,)
        IMU sample index of each keyframe.
    kf_dt_s : float
        Keyframe interval [s].
    kf_gnss : list
        GNSS epoch at each keyframe, None where there is none.
    uwb_idx : ndarray (M,)
        IMU sample index of each UWB epoch.
    kf_uwb : ndarray (M,)
        Keyframe each UWB epoch belongs to: the one at or after it, (t_{k-1}, t_k].

    Raises ``ValueError`` if ``keyframe_hz`` is not a divisor of the IMU rate, a multiple of
    the GNSS rate, or (with ranges) a divisor of the UWB rate.
    """

    def __init__(self, ds: Dataset, keyframe_hz: float, sensors: GraphSensorSettings,
                 with_ranges: bool):
        imu_rate = 1.0 / ds.dt_imu
        step = imu_rate / keyframe_hz
        if abs(step - round(step)) > 1e-9:
            raise ValueError(f"IMU rate {imu_rate:g} Hz is not a multiple of keyframe_hz")
        self.kf_idx = np.arange(0, ds.t_imu_s.size, int(round(step)))
        self.kf_dt_s = float(round(step)) * ds.dt_imu
        gnss_at = {int(i): e for e, i in enumerate(ds.gnss_imu_index)}
        self.kf_gnss = [gnss_at.get(int(i)) for i in self.kf_idx]
        n_gnss = keyframe_hz / sensors.gnss_rate_hz
        if (n_gnss < 1.0 - 1e-9 or abs(n_gnss - round(n_gnss)) > 1e-9
                or any(g is None for g in self.kf_gnss[:: int(round(n_gnss))])):
            raise ValueError(f"keyframe_hz ({keyframe_hz:g} Hz) must be a multiple of the"
                             f" GNSS rate ({sensors.gnss_rate_hz:g} Hz)")
        n_uwb = sensors.uwb_rate_hz / keyframe_hz
        if with_ranges and (n_uwb < 1.0 - 1e-9 or abs(n_uwb - round(n_uwb)) > 1e-9):
            raise ValueError(f"keyframe_hz ({keyframe_hz:g} Hz) must divide the UWB rate"
                             f" ({sensors.uwb_rate_hz:g} Hz): every keyframe needs a UWB epoch")
        self.uwb_idx = ds.uwb_imu_index
        self.kf_uwb = np.searchsorted(self.kf_idx, self.uwb_idx, side="left")


class KeyframeBuilder:
    """Builds keyframe after keyframe (:meth:`build`) from the estimates in ``est``.

    Parameters
    ----------
    ds, cfg, mode, uavs : the run's dataset, settings, ``"host"`` / ``"swarm"`` and UAVs.
    wingmen : list of Solution or None
        The wingmen's shared causal solutions at the UWB epochs (host mode).
    ranges, extra_var : ndarray (W, M) or None
        Ranges [m] (NaN: dropped) and their extra variances [m^2].
    sensors, layout, frame : noise settings, keyframe layout, tangent frame.
    store : FactorStore
        The run's store; its ``values`` are the initial guesses the linear factors are held
        around.
    max_gap_kf, keep_start_priors, merge_ranges :
        From the back-end: longest gap a wingman chain bridges, whether to keep each chain
        link's start prior in the store, whether Gaussian samples of a link are merged.

    Attributes
    ----------
    est : dict
        UAV -> (pose, velocity, bias, clock) of the previous keyframe, written by the run loop;
        clock is the bias [s], or (bias, back key) [s] with the ``"drift"`` model.
    """

    def __init__(self, ds: Dataset, cfg: GraphConfig, mode: str, uavs: list[int],
                 wingmen: list[Solution] | None, ranges, extra_var, *,
                 sensors: GraphSensorSettings, layout: KeyframeLayout,
                 frame: model.TangentFrame, store: FactorStore, max_gap_kf: int,
                 keep_start_priors: bool, merge_ranges: bool):
        self.ds, self.cfg, self.mode, self.uavs = ds, cfg, mode, uavs
        self.wingmen, self.ranges, self.extra_var = wingmen, ranges, extra_var
        self.sensors, self.layout, self.frame, self.store = sensors, layout, frame, store
        self.max_gap_kf = max_gap_kf
        self.keep_start_priors = keep_start_priors
        self.merge_ranges = merge_ranges
        self.kf_dt_s = layout.kf_dt_s
        self.drift_clock = cfg.clock_model == "drift"
        self.gm_bias = cfg.imu_bias_model == "gauss-markov"
        self.noise = FG.gnss_noise(sensors, self.kf_dt_s, drift_clock=self.drift_clock,
                                   clock_sd_floor_s=cfg.clock_sd_floor_s)
        self.bias_phi, self.bias_sd = model.bias_transition(sensors, self.kf_dt_s)
        self.range_noise = FU.RangeNoise(cfg.kernel, cfg.kernel_width)
        # Pseudorange corrections (gnss_error_states): one chain per satellite, linked
        # between consecutive GNSS keyframes (gnss_step keyframes apart).
        self.gnss_step = max(1, int(round(cfg.keyframe_hz / sensors.gnss_rate_hz)))
        self.gnss_err = None
        if cfg.gnss_error_states:
            self.gnss_err = FGE.gnss_error_model(
                cfg.correlated_sd_m(sensors.pr_sigma_m), cfg.gnss_error_tau_s,
                cfg.gnss_white_sd_m, self.gnss_step * self.kf_dt_s)
        self.gnss_err_last: dict[int, int] = {}  # satellite -> newest keyframe of its chain
        self.gnss_err_est: dict[int, float] = {}  # satellite -> estimate there [m]
        # Wingmen's shared positions in the tangent frame, once.
        self.wing_t = (None if wingmen is None
                       else [frame.to_t(w.ecef) for w in wingmen])
        # Host-centric graph with corrections: the wingmen that share theirs are conditioned
        # on the graph's corrections of their satellites, which therefore get variables too.
        self.cond_wingmen = []
        if (mode == "host" and wingmen is not None and cfg.gnss_error_states
                and cfg.wingman_corrections):
            self.cond_wingmen = [i for i, w in enumerate(wingmen) if w.corrections is not None]
        self.err_uavs = list(uavs) + [i + 1 for i in self.cond_wingmen]
        # Covariance intersection of the wingmen's marginals on the errors, equal weights:
        # each one's information increments scaled by 1 / W.
        self.info_weight = (1.0 / len(self.cond_wingmen)
                            if self.cond_wingmen and cfg.wingman_information == "intersection"
                            else 1.0)
        self.n_wingman_conditioned = 0
        self.n_wingman_information = 0
        self.share_prev: dict[int, int] = {}  # wingman -> index of its last share used
        self.est = {}
        self.est_prev_clk = {}
        self.chains: dict[int, FU.ChainEnd] = {}  # wingman uav -> end of its error chain
        self.n_factors = 0
        self.n_uwb_samples = 0
        self.n_wingman_invalid = 0  # shared wingman solutions with NaN or non-PD covariance

    def boundary_keys(self, a: int) -> list[int]:
        """The variables that factors after keyframe ``a`` share with those up to ``a``: every
        UAV's pose, velocity, IMU bias and clock keys at ``a`` (with the second-difference
        clock model the clock bias at ``a - 1`` too), each wingman's newest point if its
        error chain may continue after ``a``, and each satellite's newest correction if its
        chain may (tracked at ``a``'s GNSS keyframe, or within ``max_gap_kf``)."""
        keys = []
        for u in self.uavs:
            keys += [K.pose_key(u, a), K.vel_key(u, a), K.bias_key(u, a), K.clock_key(u, a)]
            if self.drift_clock:
                keys.append(K.clock_back_key(u, a))
            elif a >= 1:
                keys.append(K.clock_key(u, a - 1))
        for w, end in self.chains.items():
            if a - self.max_gap_kf <= end.k <= a:
                keys.append(K.point_key(w, end.k))
                if end.cond is not None:
                    keys += end.cond.g_keys
        keys += [K.gnss_error_key(s, kk) for s, kk in self.gnss_err_last.items()
                 if 0 <= a - kk < self.gnss_step or 0 <= a - kk <= self.max_gap_kf]
        return keys

    def gnss_error_keys(self, k: int) -> list[tuple[int, int]]:
        """``(satellite, key)`` of the pseudorange corrections of keyframe ``k``."""
        return [(s, K.gnss_error_key(s, kk)) for s, kk in self.gnss_err_last.items()
                if kk == k]

    def build(self, k: int):
        """Keyframe ``k``'s ``(graph, values, kinds, pred)``: its new factors, the initial
        guesses of its new variables (also inserted into the store), the kind of each factor
        and each UAV's predicted NavState."""
        ds, cfg, sensors, noise = self.ds, self.cfg, self.sensors, self.noise
        graph = gtsam.NonlinearFactorGraph()
        vals = gtsam.Values()
        kinds = []

        def add(f, kind):
            graph.add(f)
            kinds.append(kind)

        lay = self.layout
        ik = int(lay.kf_idx[k])
        pred = {}
        host_track = {}  # uav -> {imu index: predicted tangent position}
        clock_uavs = []  # UAVs whose clock transition factor is added last
        bias_uavs = []  # and whose bias transition factor (imu_bias_model "gauss-markov")
        uwb_here = np.flatnonzero(lay.kf_uwb == k)
        uwb_idx = set(int(lay.uwb_idx[j]) for j in uwb_here)
        for u in self.uavs:
            xk, vk, bk, ck = (K.pose_key(u, k), K.vel_key(u, k), K.bias_key(u, k),
                              K.clock_key(u, k))
            if k == 0:
                st = self.frame.init_state(ds, u)
                pred[u] = st
                for f, kind in FI.initial_priors(u, st, sensors):
                    add(f, kind)
                b0 = float(ds.init_clock_bias_s[u])
                if not self.drift_clock:  # the drift model's prior on [b0, d0] holds b0
                    add(FG.clock_bias_prior(u, b0, sensors), "prior")
                vals.insert(xk, st.pose())
                vals.insert(vk, st.velocity())
                vals.insert(bk, gtsam.imuBias.ConstantBias())
                vals.insert(ck, b0)
                if self.drift_clock:
                    f, back = FG.clock_state_prior(u, b0, float(ds.init_clock_drift_s_per_s[u]),
                                                   sensors, noise)
                    add(f, "prior")
                    vals.insert(K.clock_back_key(u, k), back)
                host_track[u] = {ik: st.position()}
            else:
                pose, vel, bias, clk = self.est[u]
                step = FI.imu_step(u, k, ds.imu_accel_mps2[u], ds.imu_gyro_radps[u], ds.dt_imu,
                                   int(lay.kf_idx[k - 1]), ik, pose, vel, bias,
                                   frame=self.frame, sensors=sensors,
                                   integration_cov=cfg.integration_cov,
                                   gauss_markov=self.gm_bias, bias_phi=self.bias_phi,
                                   track_at=uwb_idx)
                host_track[u] = step.track
                pred[u] = step.pred
                add(step.factor, "imu")
                if self.gm_bias:
                    bias_uavs.append(u)
                if self.drift_clock:
                    c1, q1 = clk
                    clk_pred = c1 + (c1 - q1)  # b_k = b_{k-1} + T d_{k-1}
                    vals.insert(K.clock_back_key(u, k), float(c1))
                elif k == 1:
                    clk_pred = clk
                else:
                    clk_pred = 2 * clk - self.est_prev_clk.get(u, clk)
                clock_uavs.append(u)
                vals.insert(xk, step.pred.pose())
                vals.insert(vk, step.pred.velocity())
                vals.insert(bk, step.bias_guess)
                vals.insert(ck, float(clk_pred))
            for f, kind in FG.gnss_factors(ds, u, k, lay.kf_gnss[k], pred[u], self.frame,
                                           noise, use_doppler=cfg.use_doppler,
                                           error_model=self.gnss_err):
                add(f, kind)
        err_links = self._gnss_error_variables(k, add, vals)
        self._wingman_information(k, add)
        if k > 0 and not self.drift_clock:
            self.est_prev_clk = {u: self.est[u][3] for u in self.uavs}
        else:
            self.est_prev_clk = {}
        self._uwb_factors(k, uwb_here, host_track, pred, add, vals)
        lin = self.store.values
        lin.insert(vals)
        for u in clock_uavs:  # linearised at the values they hold (no Python floats inserted)
            if self.drift_clock:
                add(FG.clock_transition_factor(u, k, noise, lin), "clock")
            else:
                add(FG.clock_difference_factor(u, k, noise, sensors, lin), "clock")
        for u in bias_uavs:
            add(FI.bias_transition_factor(u, k, self.bias_phi, self.bias_sd, lin), "bias")
        for s, k_prev, n_epochs in err_links:
            add(FGE.chain_link(s, k_prev, k, self.gnss_err, lin, n_epochs), "gnss error")
            if self.keep_start_priors:  # in case a rebuild's window cuts the chain
                key = K.gnss_error_key(s, k)
                self.store.chain_start_prior[key] = FGE.chain_start_prior(s, k, self.gnss_err)
        self.n_factors += graph.size()
        return graph, vals, kinds, pred

    def _gnss_error_variables(self, k, add, vals) -> list[tuple[int, int, int]]:
        """Insert the corrections g(s, k) of the satellites any UAV tracks at keyframe ``k``
        (initial guess: phi^n times the previous estimate, or 0), add the start prior of each
        new chain; return ``(satellite, previous keyframe, n)`` of the chains that continue:
        the satellite's previous correction, n GNSS-epoch intervals back (n > 1: it was not
        tracked in between), still within the back-end's reach (``max_gap_kf``)."""
        e = self.layout.kf_gnss[k]
        if self.gnss_err is None or e is None:
            return []
        tracked = np.isfinite(self.ds.gnss_pr_m[self.err_uavs, e]).any(axis=0)
        links = []
        for s in np.flatnonzero(tracked).tolist():
            k_prev = self.gnss_err_last.get(s)
            gap = -1 if k_prev is None else k - k_prev
            if gap >= self.gnss_step and gap <= self.max_gap_kf:  # the previous one still solved
                n_epochs = max(1, int(round(gap / self.gnss_step)))
                guess = self.gnss_err.phi**n_epochs * self.gnss_err_est.get(s, 0.0)
                links.append((s, k_prev, n_epochs))
            else:
                guess = 0.0
                add(FGE.chain_start_prior(s, k, self.gnss_err), "prior")
            vals.insert(K.gnss_error_key(s, k), float(guess))
            self.gnss_err_last[s] = k
        return links

    def _wingman_information(self, k: int, add) -> None:
        """At a GNSS keyframe, what each wingman sharing its corrections learnt about the
        errors of the satellites with a correction here since its last share used
        (:func:`.factors_gnss_error.error_information`), as a factor on those corrections,
        weighted by ``info_weight`` (``wingman_information``)."""
        e = self.layout.kf_gnss[k]
        if e is None:
            return
        for i in self.cond_wingmen:
            w = self.wingmen[i]
            sh = w.corrections
            j = sh.at_epoch(e)
            if j is None:
                continue
            T = [c for c, s in enumerate(sh.sats.tolist()) if self.gnss_err_last.get(s) == k]
            if not T:
                continue
            jp = self.share_prev.get(i)
            ix = np.ix_(T, T)
            if jp is None:
                prev_e, prev_P, phi = None, None, 0.0
            else:
                dt = float(w.t[sh.row[j]] - w.t[sh.row[jp]])
                phi = 1.0 if math.isinf(sh.tau_s) else math.exp(-dt / sh.tau_s)
                prev_e, prev_P = sh.error_m[jp, T], sh.cov_m2[jp][ix]
            g_keys = [K.gnss_error_key(int(sh.sats[c]), k) for c in T]
            try:
                Y, y = FGE.error_information(sh.error_m[j, T], sh.cov_m2[j][ix], prev_e, prev_P,
                                             sh.sd_m, phi)
                carried = (FGE.carried_information(len(T), prev_e, prev_P, sh.sd_m, phi)
                           if self.keep_start_priors and jp is not None else None)
            except np.linalg.LinAlgError:
                continue  # a singular share: this wingman adds nothing here
            self.share_prev[i] = j
            Y, y = self.info_weight * Y, self.info_weight * y
            if carried is not None:
                carried = (self.info_weight * carried[0], self.info_weight * carried[1])
            f = FGE.information_factor(g_keys, Y, y)
            if f is not None:
                add(f, "wingman corrections")
                self.n_wingman_information += 1
            if carried is not None:  # in case a rebuild's window starts the chains here
                fc = FGE.information_factor(g_keys, *carried)
                if fc is not None:
                    self.store.carried_information.setdefault(k, []).append(fc)

    def _conditioning(self, i: int, k: int, m_k: int) -> FU.Conditioning | None:
        """Wingman ``i``'s shared solution at keyframe ``k`` (UWB epoch ``m_k``) conditioned
        on the graph's corrections of the satellites it tracks there; None if it shares no
        corrections at that GNSS epoch (or the keyframe has none)."""
        e = self.layout.kf_gnss[k]
        if i not in self.cond_wingmen or e is None:
            return None
        w = self.wingmen[i]
        sh = w.corrections
        j = sh.at_epoch(e)
        if j is None or sh.row[j] != m_k:
            return None
        T = np.flatnonzero(np.isfinite(self.ds.gnss_pr_m[i + 1, e, sh.sats]))
        if T.size == 0:
            return None
        c = FU.conditioning(w.ecef[m_k], w.cov_ecef[m_k], sh.error_m[j, T],
                            sh.cross_ecef_m2[j][:, T], sh.cov_m2[j][np.ix_(T, T)],
                            [K.gnss_error_key(int(s), k) for s in sh.sats[T]], self.frame)
        if c is not None:
            self.n_wingman_conditioned += 1
        return c

    def _wingman_point(self, w_uav, k, p_w_t, cov_e, add, vals, cond=None):
        wp = FU.wingman_point(w_uav, k, p_w_t, cov_e, self.chains.get(w_uav),
                              R_et=self.frame.R_et, kf_dt_s=self.kf_dt_s,
                              tau_s=self.cfg.wingman_error_tau_s, max_gap_kf=self.max_gap_kf,
                              with_start_prior=self.keep_start_priors, cond=cond)
        if wp is None:
            self.n_wingman_invalid += 1
            return None
        add(wp.factor, wp.kind)
        if wp.start_prior is not None:  # in case a rebuild's window cuts the chain
            self.store.chain_start_prior[wp.key] = wp.start_prior
        vals.insert(wp.key, wp.value)
        self.chains[w_uav] = wp.end
        return wp.key

    def _uwb_factors(self, k, uwb_here, track, pred, add, vals):
        if self.ranges is None or uwb_here.size == 0:
            return
        lay = self.layout
        ik = int(lay.kf_idx[k])
        host = self.mode == "host"
        for i in range(self.ds.n_wingmen):
            w_uav = i + 1
            r = self.ranges[i, uwb_here]
            if not np.isfinite(r).any():
                continue  # the error chain bridges the gap (wingman_point)
            if host:
                wt = self.wing_t[i]
                m_k = int(np.searchsorted(lay.uwb_idx, ik))
                if m_k >= lay.uwb_idx.size or lay.uwb_idx[m_k] != ik:
                    continue  # no shared wingman solution at this keyframe
                other_key = self._wingman_point(w_uav, k, wt[m_k],
                                                self.wingmen[i].cov_ecef[m_k], add, vals,
                                                self._conditioning(i, k, m_k))
                if other_key is None:
                    continue  # no usable shared solution (counted in info)
                p_w_fold = FU.wing_arc_end(wt, m_k, k, lay.kf_idx, lay.uwb_idx)

                def wing_pos(m, wt=wt):
                    return wt[m]
            else:
                other_key = K.pose_key(w_uav, k)
                p_w_fold = pred[w_uav].position()

                def wing_pos(m, w_uav=w_uav):
                    return track[w_uav][int(lay.uwb_idx[m])]
            r_c, var = FU.link_ranges(
                r, uwb_here, lay.uwb_idx, ik, track[0], pred[0].position(), p_w_fold, wing_pos,
                self.sensors.uwb_sigma_m,
                None if self.extra_var is None else self.extra_var[i])
            self.n_uwb_samples += len(r_c)
            if self.merge_ranges:
                r_c, var = FU.merge_gaussian(r_c, var)
            for r_j, var_j in zip(r_c, var, strict=True):
                add(FU.range_factor(k, other_key, r_j, self.range_noise(var_j), to_point=host),
                    "uwb")
