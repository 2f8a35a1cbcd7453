"""Estimation core: pure maths (numpy/scipy only; no I/O, no clocks).

Public surface used by the runtime, the offline analyser and the tests.
"""
from .gpc import GpcBasis, Family, LEGENDRE, num_terms, total_degree_indices
from .gpc_ekf import EstimatorFlag, GpcEkfConfig, EstimateResult, RegressionGpcEkf, hfltm_config
from .models import Hfltm, HfltmInertia, HfltmFriction, HfltmAero, WARP, warp_mode, friction_sign_gains, hfltm_for, Mltm, Ltm, RollPlane, SpringMass, SpringMassDamper, derived_geometry, G_MPS2, CORNERS

__all__ = [
    "GpcBasis", "Family", "LEGENDRE", "num_terms", "total_degree_indices",
    "EstimatorFlag", "GpcEkfConfig", "EstimateResult", "RegressionGpcEkf", "hfltm_config",
    "Hfltm", "HfltmInertia", "HfltmFriction", "HfltmAero", "WARP", "warp_mode", "friction_sign_gains", "hfltm_for", "Mltm", "Ltm", "RollPlane", "SpringMass", "SpringMassDamper", "derived_geometry",
    "G_MPS2", "CORNERS",
]
