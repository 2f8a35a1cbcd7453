"""Build hook for the one compiled part, rt._kernel (all metadata is in pyproject.toml).

The extension is optional: without a C compiler the install still succeeds and the
Pipeline runs its numpy reference path (``rt.kernel.UNAVAILABLE`` says why).
"""
from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "rt._kernel",
            sources=["rt/_kernel.c"],
            # IEEE semantics kept (no -ffast-math): the kernel's NaN and inf guards rely on them
            extra_compile_args=["-O2", "-std=c99", "-Wall", "-Wno-unused-function"],
            optional=True,
        )
    ]
)
