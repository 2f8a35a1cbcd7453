"""Files that travel with the package: the DBC, example configs and the deployment files.

They live in the repository as ``dbc/``, ``config/`` and ``deploy/`` and are installed as
the packages ``rt.dbc``, ``rt.examples`` and ``rt.deploy`` (pyproject.toml), so the same
lookup works in a source checkout, an editable install and a wheel on the gateway.
"""
from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["dbc_path", "example_config", "example_configs", "deploy_file"]


def _file(package: str, name: str) -> Path:
    p = resources.files(package) / name
    if not p.is_file():
        raise FileNotFoundError(f"{name} is not in the installed package {package} (a broken install?)")
    # the packages are installed as plain directories (never zipped), so this is a real path
    return Path(str(p))


def dbc_path() -> Path:
    """The shipped ``rt.dbc``."""
    return _file("rt.dbc", "rt.dbc")


def example_configs() -> list[str]:
    """Names of the shipped example configs (without ``.toml``)."""
    return sorted(p.name[:-5] for p in resources.files("rt.examples").iterdir() if p.name.endswith(".toml"))


def example_config(name: str) -> Path:
    """A shipped example config by name (``defender110``)."""
    return _file("rt.examples", name if name.endswith(".toml") else f"{name}.toml")


def deploy_file(name: str) -> Path:
    """A shipped deployment file (``rt.service``, ``80-rt-can.network``, ...)."""
    return _file("rt.deploy", name)
