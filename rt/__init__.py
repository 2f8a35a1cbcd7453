"""rt: real-time vehicle stability controller (HFLTM gPC-EKF, normal-force mapping, warnings).

Importing ``rt`` caps the BLAS thread pools at one thread unless the caller set
them: every matrix here is at most 30 x 20, and a threaded OpenBLAS made one
HFLTM step ~6x slower (170 us instead of 28 us) as soon as a second process
competed for the two cores.  Set ``OPENBLAS_NUM_THREADS`` yourself to override.
"""
import os as _os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

__version__ = "0.2.0"
