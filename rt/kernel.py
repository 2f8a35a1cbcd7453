"""The compiled Pipeline step (``rt/_kernel.c``) and how a Pipeline hands it its buffers.

The Python modules (:mod:`rt.estimation.gpc_ekf`, :mod:`rt.stability.mapping`,
:mod:`rt.stability.warnings`, wired by :mod:`rt.pipeline`) are the reference
implementation; the kernel is their transcription into C for the one production
configuration (HFLTM, either filter mode), so that one step costs a few microseconds
instead of some forty.  ``tests/test_kernel.py`` runs both on the same drives.

Backends, chosen per Pipeline (``Pipeline(config, backend=...)``, ``--backend`` on
``rt run`` and ``rt analyze``, or ``RT_BACKEND`` in the environment):

* ``auto`` (default): compiled when the extension is built and the model is HFLTM,
  the Python path otherwise;
* ``compiled``: the kernel, or a clear error saying why it cannot be used;
* ``numpy``: the Python reference path.

The kernel is built by ``pip install`` (a C compiler and the Python headers are
needed; the build is optional, and without it ``auto`` falls back to numpy and says so).
"""
from __future__ import annotations

import math
import os
from typing import TYPE_CHECKING, Any

import numpy as np

from .layout import REC, SC
from .stability.warnings import TTL_MODELS

if TYPE_CHECKING:                               # pragma: no cover
    from .pipeline import Pipeline

try:
    from . import _kernel
    UNAVAILABLE = ""
except ImportError as exc:                      # not built (no compiler at install time)
    _kernel = None
    UNAVAILABLE = f"the compiled kernel rt._kernel is not built ({exc}); reinstall with a C compiler " \
                  "(pip install -e .) to get it"

BACKENDS = ("auto", "compiled", "numpy")

# the kernel's scalar report and run_rows' record row: rt/layout.py (rt/_layout.h in C)
SC_FIELDS = SC.names()
REC_FIELDS = REC.names()
REC_W = REC.size
ENTRY_NAMES = ("none", "caution", "warning", "critical", "invalid")

def _source_sha() -> str | None:
    import hashlib
    import pathlib

    here = pathlib.Path(__file__).parent
    src = [here / "_kernel.c", here / "_layout.h"]            # as setup.py hashes them
    if not all(p.exists() for p in src):
        return None
    return hashlib.sha256(b"".join(p.read_bytes() for p in src)).hexdigest()[:16]


if _kernel is not None:                         # a stale build is not used
    if (tuple(getattr(_kernel, "SC_NAMES", "").split(",")) != SC_FIELDS
            or tuple(getattr(_kernel, "REC_NAMES", "").split(",")) != REC_FIELDS):
        UNAVAILABLE = "the built rt._kernel has other layouts than rt/layout.py; rebuild it (pip install -e .)"
        _kernel = None
    elif _source_sha() not in (None, getattr(_kernel, "SOURCE_SHA", "")):
        UNAVAILABLE = ("the built rt._kernel is older than rt/_kernel.c (edited since the build); "
                       "rebuild it (pip install -e .)")
        _kernel = None


def resolve(backend: str | None, model: Any) -> tuple[str, str]:
    """(``compiled`` | ``numpy``, reason) for a requested backend; raises ValueError if impossible."""
    from .estimation import Hfltm

    req = backend or os.environ.get("RT_BACKEND", "") or "auto"
    if req not in BACKENDS:
        raise ValueError(f"backend {req!r}: must be one of {', '.join(BACKENDS)}")
    why = UNAVAILABLE or ("" if isinstance(model, Hfltm) else
                          f"the compiled kernel implements HFLTM only, not {type(model).__name__}")
    if req == "numpy":
        return "numpy", "requested"
    if why:
        if req == "compiled":
            raise ValueError(f"backend 'compiled' is not available: {why}")
        return "numpy", why
    return "compiled", "built" if req == "auto" else "requested"


def make_kernel(pipe: "Pipeline"):
    """A kernel working in place on the pipeline's estimator, mapping and monitor buffers."""
    est, mp, mon = pipe.estimator, pipe.mapping, pipe.monitor
    cfg, scfg, veh = est.config, mon.config, pipe.config.vehicle
    n = est.n
    std = np.asarray(cfg.prior_std, dtype=float)
    scale = np.where(std > 0, std, 1.0)
    f64 = lambda x: np.ascontiguousarray(x, dtype=float)            # noqa: E731
    pipe._sc = np.zeros(len(SC_FIELDS))
    pipe._entries = np.zeros(8, dtype=np.int64)
    spec = {
        "n": n, "m": est.m, "S": est.S, "N": est.N, "sqrt_mode": int(est._sqrt), "add_on": int(est._add_on),
        "vif_on": int(est._vif_on), "decim": est._decim, "every": est._every,
        "nis_gate": float(cfg.nis_gate), "accel_noise": float(cfg.accel_noise_mps2), "lam_x": est._lam_x,
        "conv_rows": est._hist.shape[0],
        "prior": f64(est._prior), "A": f64(est._A), "A_pinv": f64(est._A_pinv), "add": f64(est._add),
        "add_coef": f64(est._add_coef), "scale": f64(scale), "R": f64(cfg.meas_var),
        "sqrtR": f64(np.sqrt(cfg.meas_var)), "meas_mode": f64(cfg.meas_mode or np.zeros(est.m)),
        "rwq": f64(np.sqrt(np.asarray(cfg.rw_rate) * cfg.dt_s)), "lower": f64(cfg.lower),
        "upper": f64(cfg.upper), "rms_min2": f64(est._rms_min2), "ivif_min": f64(est._ivif_min),
        "in_vif": f64(est.config.excite_in_vif),
        "conv_drift": f64(cfg.conv_drift), "conv_std": f64(cfg.conv_std),
        # state the Python objects own and show
        "coef": est.coef, "u": est.u, "z": est.z, "std": est.result.std, "predicted": est.result.predicted,
        "innovation": est.result.innovation, "converged": est.result.converged.view(np.uint8),
        "excited": est.result.excited.view(np.uint8), "J": est._J, "conv_hist": est._hist,
        "static": pipe._static, "force": mp.result.force_N, "band_std": mp.result.std_N,
        "ttl": mon.result.ttl_s, "sforce": mon.result.force_N, "traction": mon.result.traction.view(np.uint8),
        "entries": pipe._entries, "sc": pipe._sc,
        # pipeline, mapping and monitor constants
        "L": float(veh.wheelbase_m), "B": float(veh.track_m), "std_limit": pipe._std_limit,
        "dt_nom": float(cfg.dt_s), "map_coef": f64(mp.coef), "map_friction_gain": f64(mp.friction_gain),
        "map_prior_coef": f64(mp.config.prior_coef or mp.coef), "map_ay_range": float(mp.config.ay_range_mps2),
        "unsprung": f64(veh.unsprung_mass_kg), "bar": f64(pipe._bar),
        "imu_lever": f64(mp.lever.as_array()), "unsprung_at_strut": f64(mp.unsprung_at_strut),
        "friction_sign_gain": f64(pipe._fgain), "tyre_roll_gain": float(mp.tyre_roll_gain),
        "h_s": float(mp.config.h_s_m),
    }
    for key in ("caution_ltr", "warning_ltr", "critical_ltr", "caution_ttl_s", "warning_ttl_s",
                "critical_load_frac", "critical_ttl_s", "ltr_context", "traction_load_frac", "ttl_load_frac",
                "ltr_hysteresis", "hold_s", "enter_s", "force_filter_hz", "rate_filter_hz",
                "ttl_tau_s", "tyre_mu"):
        spec[key] = float(getattr(scfg, key))
    spec["cg_height_m"] = float(mon.h)               # the vehicle's (or the default), as the numpy monitor's
    spec["ttl_model"] = TTL_MODELS.index(scfg.ttl_model)
    for key in ("coef", "u", "z", "J", "conv_hist"):
        arr = spec[key]
        if not (arr.flags.c_contiguous and arr.dtype == np.float64):
            raise ValueError(f"kernel: estimator buffer {key} is not a contiguous float64 array")
    return _kernel.Kernel(spec)


# the order in which sync unpacks Kernel.step's report tuple: the scalar report's (rt/layout.py);
# rt.kernel refuses to load if the two differ (a field added to SC must be added here)
_SYNC_ORDER = ("nis", "flags", "steps", "skipped", "resets", "outliers", "sprung_mass_kg", "a_m", "l_m",
               "sigma_m_kg", "sigma_a_m", "sigma_l_m", "valid", "level", "ltr", "ltr_front", "ltr_rear", "ssf",
               "threshold_g", "threshold_low_g", "margin", "min_load_frac", "latched", "yaw_acc",
               "monitor_nonfinite", "mapping_nonfinite")
if _SYNC_ORDER != SC_FIELDS:                    # pragma: no cover - a layout edit without this one
    raise ImportError("rt.kernel.sync unpacks another scalar report than rt/layout.py's SC: update _SYNC_ORDER "
                      "and sync together")


def sync(pipe: "Pipeline", rep: tuple) -> None:
    """Copy the kernel's report tuple (``Kernel.step``, ``Kernel.report``: level changed, then the
    scalar report's fields in :data:`_SYNC_ORDER`, already ints, bools and floats) into the
    pipeline's result objects.

    Straight-line on purpose: it runs after every compiled step, and a loop of ``setattr`` over
    a dict of the report cost a third of the step.
    """
    (changed, nis, flags, steps, skipped, resets, outliers, ms, a_m, l_m, sm, sa, sl, valid, level, ltr, ltr_f,
     ltr_r, ssf, thr, thr_low, margin, min_load, latched, _yaw_acc, mon_nf, map_nf) = rep
    res = pipe.result
    e = res.estimate
    e.nis, e.flags, e.steps, e.skipped, e.resets, e.outliers = nis, flags, steps, skipped, resets, outliers
    res.sprung_mass_kg, res.a_m, res.l_m, res.sigma_m_kg, res.sigma_a_m, res.sigma_l_m = ms, a_m, l_m, sm, sa, sl
    res.valid = valid
    s = res.stability
    s.level, s.ltr, s.ltr_front, s.ltr_rear, s.ssf = level, ltr, ltr_f, ltr_r, ssf
    s.threshold_g, s.threshold_low_g, s.margin, s.min_load_frac = thr, thr_low, margin, min_load
    s.nonfinite = mon_nf
    pipe.mapping.result.nonfinite = map_nf
    pipe._latched = latched
    if changed:
        counts = pipe._entries.tolist()
        ent = s.entries
        for i, name in enumerate(ENTRY_NAMES):
            ent[name] = counts[i]


def nan_or(x: float | None) -> float:
    return math.nan if x is None else x
