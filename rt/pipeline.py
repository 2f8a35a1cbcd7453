"""The one place that wires estimation (and, as it lands, stability) per sample.

The real-time loop and ``rt analyze`` both drive a :class:`Pipeline`: typed sensor
samples in, estimates out.  No I/O and no clock here; the caller owns both.
"""
from __future__ import annotations

import numpy as np

from .config import ControllerConfig
from .estimation import EstimateResult, Hfltm, RegressionGpcEkf, derived_geometry

__all__ = ["Pipeline"]


class Pipeline:
    """Per-sample processing: HFLTM gPC-EKF over strut forces and accelerations.

    ``step(strut_force_N, az_body_mps2, ax_mps2, ay_mps2)`` takes arrays of four
    (corner order fl fr rl rr) and two scalars and returns the estimator's result
    (the filter's own buffers: copy what you keep).
    """

    def __init__(self, config: ControllerConfig) -> None:
        self.config = config
        veh = config.vehicle
        self.model = Hfltm(wheelbase_m=veh.wheelbase_m, track_m=veh.track_m)
        self.estimator = RegressionGpcEkf(self.model, config.estimator)
        self._u = self.estimator.u              # write straight into the filter's buffers
        self._z = self.estimator.z
        self._u_az = self._u[0:4]

    def reset(self) -> None:
        self.estimator.reset()

    def step(self, strut_force_N: np.ndarray, az_body_mps2: np.ndarray, ax_mps2: float,
             ay_mps2: float) -> EstimateResult:
        u = self._u
        np.copyto(self._u_az, az_body_mps2)
        u[4] = ax_mps2
        u[5] = ay_mps2
        np.copyto(self._z, strut_force_N)
        return self.estimator.step_in_place()

    def step_uz(self, u: np.ndarray, z: np.ndarray) -> EstimateResult:
        """The same step from a ready input vector ``u = [az_fl, az_fr, az_rl, az_rr, ax, ay]``."""
        np.copyto(self._u, u)
        np.copyto(self._z, z)
        return self.estimator.step_in_place()

    def geometry(self, mean: np.ndarray | None = None) -> dict[str, float]:
        """Total sprung mass and CG position [124]-[125] from the corner masses."""
        m = self.estimator.result.mean if mean is None else mean
        veh = self.config.vehicle
        return derived_geometry(m[:4], veh.wheelbase_m, veh.track_m)

    def geometry_std(self) -> dict[str, float]:
        """Standard deviations of the derived quantities, through the gPC samples.

        The derived functions are evaluated at every collocation sample and projected
        back onto the basis, so their spread includes the corner-mass correlations.
        """
        est = self.estimator
        P = est.samples()
        veh = self.config.vehicle
        m = P[:, :4].sum(axis=1)
        a = (P[:, 2] + P[:, 3]) * veh.wheelbase_m / m
        l_ = (P[:, 1] + P[:, 3]) * veh.track_m / m
        coef = est.basis.A_pinv @ np.column_stack([m, a, l_])
        std = np.sqrt((coef[1:] ** 2).sum(axis=0))
        return {"sprung_mass_kg": float(std[0]), "a_m": float(std[1]), "l_m": float(std[2])}
