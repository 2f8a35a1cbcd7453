"""The arrow of dependencies: the maths packages import no I/O, clock or bus library."""
import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1] / "rt"
ALLOWED = {"numpy", "scipy", "math", "enum", "dataclasses", "typing", "itertools", "functools",
           "collections", "__future__", "abc"}


@pytest.mark.parametrize("package", ["estimation", "stability"])
def test_pure_packages_import_only_maths(package):
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, f"no modules found in rt/{package}"
    bad = []
    for path in files:
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            for name in names:
                if name.split(".")[0] not in ALLOWED:
                    bad.append(f"{path.relative_to(ROOT.parent)}:{node.lineno} imports {name}")
    assert not bad, "\n".join(bad)


def test_compiled_kernel_is_pure_maths_too():
    """rt/_kernel.c (the compiled Pipeline step) includes no I/O or clock header and calls none."""
    import re

    src = (ROOT / "_kernel.c").read_text()
    includes = set(re.findall(r"#include\s*<([^>]+)>", src))
    assert includes == {"Python.h", "math.h", "string.h", "stdlib.h"}, includes
    code = re.sub(r"/\*.*?\*/", "", src, flags=re.S)        # comments may name anything
    forbidden = ("printf", "fopen", "fwrite", "fread", "socket", "recv(", "send(", "clock_gettime", "time(",
                 "sleep", "getenv", "system(")
    hits = [f for f in forbidden if f in code]
    assert not hits, hits
    # memory is taken once, at construction (Kernel_init), never in a step
    assert code.count("calloc(") == 1 and "malloc(" not in code and "realloc(" not in code
