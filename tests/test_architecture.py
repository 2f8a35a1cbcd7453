"""The arrow of dependencies: the maths packages import no I/O, clock or bus library."""
import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1] / "rt"
ALLOWED = {"numpy", "scipy", "math", "enum", "dataclasses", "typing", "itertools", "functools",
           "collections", "__future__", "abc"}


def imported_modules(path: pathlib.Path, top: pathlib.Path, top_name: str) -> list[tuple[int, str]]:
    """Every module a file imports, as an absolute name: relative imports resolved against
    the file's own package (``from ..drivers import bus`` in rt/stability/x.py is rt.drivers.bus)."""
    rel = path.relative_to(top).with_suffix("")
    parts = [*top_name.split("."), *rel.parts]
    package = parts[:-1]                    # the package a module (or an __init__) belongs to
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                base = node.module or ""
            else:
                up = package[:len(package) - (node.level - 1)]
                assert up, f"{path}:{node.lineno}: relative import above the top package"
                base = ".".join(up + ([node.module] if node.module else []))
            if node.module is None and node.level:
                out += [(node.lineno, f"{base}.{a.name}") for a in node.names]    # from . import x: module x
            else:
                out.append((node.lineno, base))
    return out


@pytest.mark.parametrize("package", ["estimation", "stability"])
def test_pure_packages_import_only_maths(package):
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, f"no modules found in rt/{package}"
    bad = []
    for path in files:
        for lineno, name in imported_modules(path, ROOT, "rt"):
            first = name.split(".")[0]
            if first == "rt":
                # inside the project the pure packages may use only each other
                if name.split(".")[1] not in ("estimation", "stability"):
                    bad.append(f"{path.relative_to(ROOT.parent)}:{lineno} imports {name}")
            elif first not in ALLOWED:
                bad.append(f"{path.relative_to(ROOT.parent)}:{lineno} imports {name}")
    assert not bad, "\n".join(bad)


def test_relative_imports_are_resolved(tmp_path):
    """The checker itself: a relative import of the drivers from a pure package is caught."""
    pkg = tmp_path / "rt" / "stability"
    pkg.mkdir(parents=True)
    f = pkg / "warnings.py"
    f.write_text("from ..drivers import bus\nfrom . import mapping\nfrom .mapping import FEATURES\nimport numpy\n")
    names = [n for _, n in imported_modules(f, tmp_path / "rt", "rt")]
    assert names == ["rt.drivers", "rt.stability.mapping", "rt.stability.mapping", "numpy"]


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
