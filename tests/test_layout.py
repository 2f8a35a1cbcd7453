"""One definition of the step's layouts (issue 17): rt/layout.py is the table, rt/_layout.h is
generated from it, the built kernel carries the names it was compiled with."""
from __future__ import annotations

import pathlib

import numpy as np
import pytest

import rt.kernel as kn
from rt.layout import REC, SC, Layout, header

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_the_checked_in_header_is_what_the_table_generates():
    assert (ROOT / "rt" / "_layout.h").read_text() == header(), \
        "rt/_layout.h is stale: python -m rt.layout > rt/_layout.h, then pip install -e ."


def test_the_built_kernel_has_the_tables_names():
    if kn.UNAVAILABLE:
        pytest.skip(f"the compiled kernel is not built here: {kn.UNAVAILABLE} (.ci/run requires it)")
    assert tuple(kn._kernel.SC_NAMES.split(",")) == SC.names() == kn.SC_FIELDS
    assert tuple(kn._kernel.REC_NAMES.split(",")) == REC.names() == kn.REC_FIELDS
    assert kn._kernel.SC_N == SC.size and kn._kernel.REC_N == REC.size


def test_layout_offsets_slices_and_names():
    lay = Layout("X", (("a", 1), ("v", 3), ("b", 1)))
    assert lay.size == 5 and lay.index("a") == 0 and lay.slice("v") == slice(1, 4) and lay.index("b") == 4
    assert lay.names() == ("a", "v0", "v1", "v2", "b")
    with pytest.raises(KeyError, match="group of 3"):
        lay.index("v")
    with pytest.raises(ValueError, match="twice"):
        Layout("Y", (("a", 1), ("a", 1)))
    row = np.arange(REC.size, dtype=float)
    assert row[REC.slice("nf_std")].tolist() == [75.0, 76.0, 77.0, 78.0]   # as the C writes REC_NF_STD + i (4 x 17 + 7)


def test_header_defines_every_field_and_the_enums():
    h = header()
    for lay in (SC, REC):
        for name, _ in lay.fields:
            assert f"#define {lay.prefix}_{name.upper()} {lay.offset[name]}" in h
    assert "#define F_SKIPPED 1" in h and "#define F_OUTLIER 64" in h and "#define LV_INVALID 7" in h
