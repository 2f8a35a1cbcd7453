"""Build hook for the one compiled part, rt._kernel (all metadata is in pyproject.toml).

The extension is optional: without a C compiler the install still succeeds and the
Pipeline runs its numpy reference path (``rt.kernel.UNAVAILABLE`` says why).
"""
import hashlib
import pathlib

from setuptools import Extension, setup

# the sources' hash goes into the build, so that rt/kernel.py can refuse a stale .so (the
# layouts header is generated from rt/layout.py: tests/test_layout.py keeps it so)
HERE = pathlib.Path(__file__).parent / "rt"
SHA = hashlib.sha256(b"".join((HERE / f).read_bytes() for f in ("_kernel.c", "_layout.h"))).hexdigest()[:16]

setup(
    ext_modules=[
        Extension(
            "rt._kernel",
            sources=["rt/_kernel.c"],
            depends=["rt/_layout.h"],
            define_macros=[("RT_KERNEL_SRC_SHA", f'"{SHA}"')],
            # IEEE semantics kept (no -ffast-math): the kernel's NaN and inf guards rely on them;
            # -O3 for the vectorised outer products of the step (1 us of the 7: README, `rt run` figures)
            extra_compile_args=["-O3", "-std=c99", "-Wall", "-Wno-unused-function"],
            optional=True,
        )
    ]
)
