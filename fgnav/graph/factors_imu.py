"""IMU factors of one UAV: initial priors, preintegrated IMU factors, bias transitions.

Pure functions of the dataset's IMU samples, the keys (:mod:`.keys`), the sensor noise
(:class:`.settings.GraphSensorSettings`) and the tangent frame (:class:`.model.TangentFrame`).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from fgnav.graph import keys as K
from fgnav.graph import model
from fgnav.graph.settings import GraphSensorSettings

__all__ = ["pose_prior_noise", "initial_priors", "ImuStep", "imu_step", "bias_transition_factor"]


def pose_prior_noise(st: gtsam.NavState, sensors: GraphSensorSettings):
    """Gaussian noise (6, 6) of the initial pose prior, gtsam tangent order [rot, trans].

    The ENU tilt sigmas ``init_att_sd_rad`` (floored at 1e-6 rad) are resolved in the body
    frame of ``st``; the translation block is isotropic with ``init_pos_sd_m`` (floored at
    1 mm).
    """
    sd_t = np.array(sensors.init_att_sd_rad)  # ENU tilt sigmas, resolved in the tangent frame
    R_bt = st.attitude().matrix().T
    cov_rot = R_bt @ np.diag(np.maximum(sd_t, 1e-6) ** 2) @ R_bt.T
    cov = np.zeros((6, 6))
    cov[:3, :3] = cov_rot
    cov[3:, 3:] = np.eye(3) * max(sensors.init_pos_sd_m, 1e-3) ** 2
    return gtsam.noiseModel.Gaussian.Covariance(cov)


def initial_priors(u: int, st: gtsam.NavState, sensors: GraphSensorSettings) -> list:
    """Priors on UAV ``u``'s pose, velocity and IMU bias at keyframe 0, as ``(factor, kind)``.

    ``st``: the dataset's initial solution (never truth); the bias prior is zero-mean with
    :func:`.model.bias_prior_sigmas`.
    """
    xk, vk, bk = K.pose_key(u, 0), K.vel_key(u, 0), K.bias_key(u, 0)
    return [
        (gtsam.PriorFactorPose3(xk, st.pose(), pose_prior_noise(st, sensors)), "prior"),
        (gtsam.PriorFactorVector(vk, st.velocity(), gtsam.noiseModel.Isotropic.Sigma(
            3, max(sensors.init_vel_sd_mps, 1e-4))), "prior"),
        (gtsam.PriorFactorConstantBias(bk, gtsam.imuBias.ConstantBias(),
                                       gtsam.noiseModel.Diagonal.Sigmas(
                                           model.bias_prior_sigmas(sensors))), "prior"),
    ]


@dataclass(frozen=True)
class ImuStep:
    """One keyframe interval of UAV ``u``'s IMU (:func:`imu_step`).

    Attributes
    ----------
    factor : gtsam factor
        ``CombinedImuFactor`` (random-walk biases) or ``ImuFactor`` (Gauss-Markov biases).
    pred : gtsam.NavState
        The IMU prediction of keyframe k from the estimate of keyframe k-1.
    bias_guess : gtsam.imuBias.ConstantBias
        Initial guess of the bias at k.
    track : dict
        IMU sample index -> predicted tangent position [m] (3,), at the requested indices
        and at keyframe k.
    """

    factor: object
    pred: gtsam.NavState
    bias_guess: object
    track: dict


def imu_step(u: int, k: int, accel, gyro, dt_imu_s: float, i0: int, ik: int,
             pose: gtsam.Pose3, vel, bias, *, frame: model.TangentFrame,
             sensors: GraphSensorSettings, integration_cov: float, gauss_markov: bool,
             bias_phi: np.ndarray, track_at: set) -> ImuStep:
    """Preintegrate UAV ``u``'s IMU samples ``i0 .. ik-1`` (``accel``, ``gyro`` (N, 3) in the
    body frame [m/s^2, rad/s], spacing ``dt_imu_s``) from the estimate (``pose``, ``vel``,
    ``bias``) of keyframe k-1 into the IMU factor between keyframes k-1 and k.

    ``n_gravity`` is taken at the start position (:meth:`.model.TangentFrame.n_gravity`).
    ``gauss_markov``: an ``ImuFactor`` (the biases carried by :func:`bias_transition_factor`)
    and the bias guess ``diag(bias_phi) b_{k-1}``; otherwise a ``CombinedImuFactor`` and the
    bias guess ``b_{k-1}``. ``track_at``: IMU indices (excluding ``ik``) where the predicted
    position is recorded.
    """
    xk, vk, bk = K.pose_key(u, k), K.vel_key(u, k), K.bias_key(u, k)
    st0 = gtsam.NavState(pose, vel)
    params = model.imu_params(sensors, frame.n_gravity(pose.translation()), frame.omega_t,
                              integration_cov, combined=not gauss_markov)
    pim = (gtsam.PreintegratedImuMeasurements if gauss_markov
           else gtsam.PreintegratedCombinedMeasurements)(params, bias)
    track = {}
    for i in range(i0, ik):
        pim.integrateMeasurement(accel[i], gyro[i], dt_imu_s)
        if (i + 1) in track_at and (i + 1) != ik:
            track[i + 1] = pim.predict(st0, bias).position()
    nxt = pim.predict(st0, bias)
    track[ik] = nxt.position()
    if gauss_markov:
        factor = gtsam.ImuFactor(K.pose_key(u, k - 1), K.vel_key(u, k - 1), xk, vk,
                                 K.bias_key(u, k - 1), pim)
        bv = bias_phi * bias.vector()
        bias = gtsam.imuBias.ConstantBias(bv[:3], bv[3:])
    else:
        factor = gtsam.CombinedImuFactor(K.pose_key(u, k - 1), K.vel_key(u, k - 1), xk, vk,
                                         K.bias_key(u, k - 1), bk, pim)
    return ImuStep(factor=factor, pred=nxt, bias_guess=bias, track=track)


def bias_transition_factor(u: int, k: int, phi: np.ndarray, sd: np.ndarray,
                           lin: gtsam.Values):
    """The linear bias transition b(u, k) - diag(phi) b(u, k-1) ~ N(0, diag(sd^2))
    (:func:`.model.bias_transition_factor`), linearised at ``lin`` (holding both keys)."""
    return model.bias_transition_factor(K.bias_key(u, k - 1), K.bias_key(u, k), phi, sd, lin)
