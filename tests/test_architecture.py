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
