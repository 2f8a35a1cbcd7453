"""Drive logs: the one CSV(+gz) + JSON-sidecar format of docs/LOG_FORMAT.md.

Reading validates what every consumer relies on and says exactly what is wrong:
a missing required column, a non-numeric cell (column, line and file), a time
column that does not strictly increase.  Empty cells stay NaN ("no new sample at
this row"); they are never turned into zero.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

CORNERS = ("fl", "fr", "rl", "rr")

#: what the estimator cannot run without
REQUIRED = (("t_s",) + tuple(f"strut_force_{c}_N" for c in CORNERS)
            + tuple(f"az_body_{c}_mps2" for c in CORNERS) + ("ax_mps2", "ay_mps2"))
#: the format's other named columns (all optional)
OPTIONAL = (tuple(f"strut_disp_{c}_m" for c in CORNERS) + tuple(f"az_unsprung_{c}_mps2" for c in CORNERS)
            + ("az_mps2", "roll_rate_radps", "pitch_rate_radps", "yaw_rate_radps", "speed_mps", "steer_rad"))


class LogError(ValueError):
    """A drive log that cannot be used, with the file, column and line named."""


@dataclass
class DriveLog:
    path: Path
    columns: dict[str, np.ndarray]
    sidecar: dict[str, Any] = field(default_factory=dict)

    @property
    def t_s(self) -> np.ndarray:
        return self.columns["t_s"]

    @property
    def n_rows(self) -> int:
        return int(self.t_s.size)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0]) if self.n_rows > 1 else 0.0

    def has(self, name: str) -> bool:
        return name in self.columns and bool(np.isfinite(self.columns[name]).any())

    def vehicle(self) -> dict[str, Any]:
        return dict(self.sidecar.get("vehicle", {}))

    def truth(self) -> dict[str, Any]:
        return dict(self.sidecar.get("truth", {}))


def sidecar_path(path: str | Path) -> Path:
    p = Path(path)
    name = p.name
    for suffix in (".csv.gz", ".csv", ".log", ".asc", ".blf", ".trc"):
        if name.endswith(suffix):
            return p.with_name(name[: -len(suffix)] + ".json")
    return p.with_suffix(".json")


def read_log(path: str | Path, required: Iterable[str] = REQUIRED) -> DriveLog:
    import pandas as pd

    p = Path(path)
    if not p.exists():
        raise LogError(f"{p}: no such file")
    cols = _read_numeric(p, pd)
    if cols is None:
        # The fast parse failed on some cell: read as text to say which column and line.
        df = _read_csv(p, pd, dtype=str)
        cols = {}
        for name in df.columns:
            raw = df[name]
            num = pd.to_numeric(raw, errors="coerce")
            bad = num.isna() & raw.notna()
            if bad.any():
                i = int(np.argmax(bad.to_numpy()))
                raise LogError(f"{p}: column {name!r}, line {i + 2}: {raw.iloc[i]!r} is not a number")
            cols[str(name)] = num.to_numpy(dtype=float)
    missing = [c for c in required if c not in cols]
    if missing:
        names = list(cols)
        raise LogError(f"{p}: missing required column(s) {', '.join(missing)} "
                       f"(docs/LOG_FORMAT.md; present: {', '.join(names[:12])}"
                       f"{' ...' if len(names) > 12 else ''})")
    if not cols or len(next(iter(cols.values()))) == 0:
        raise LogError(f"{p}: no data rows")
    t = cols["t_s"]
    if np.isnan(t).any():
        i = int(np.argmax(np.isnan(t)))
        raise LogError(f"{p}: column 't_s', line {i + 2}: empty (every row needs a time)")
    dt = np.diff(t)
    if (dt <= 0).any():
        i = int(np.argmax(dt <= 0)) + 1
        raise LogError(f"{p}: column 't_s', line {i + 2}: time {t[i]!r} does not increase "
                       f"(previous row {t[i - 1]!r}); t_s must be strictly increasing")
    side = {}
    sp = sidecar_path(p)
    if sp.exists():
        try:
            side = json.loads(sp.read_text())
        except json.JSONDecodeError as e:
            raise LogError(f"{sp}: sidecar is not valid JSON: {e}") from None
        if not isinstance(side, dict):
            raise LogError(f"{sp}: sidecar must be a JSON object")
    return DriveLog(p, cols, side)


def _read_csv(p: Path, pd, dtype):
    try:
        return pd.read_csv(p, dtype=dtype, keep_default_na=False, na_values=[""], compression="infer")
    except (OSError, EOFError, UnicodeDecodeError) as e:
        raise LogError(f"{p}: cannot read as CSV: {e}") from None
    except pd.errors.ParserError as e:
        raise LogError(f"{p}: malformed CSV: {e}") from None
    except pd.errors.EmptyDataError:
        raise LogError(f"{p}: empty file (a header row is required)") from None


def _read_numeric(p: Path, pd) -> dict[str, np.ndarray] | None:
    """Every column parsed straight to float64 by pandas' C parser (about 4x faster than
    text then ``to_numeric``); None when a cell is not a number (the caller then names it)."""
    try:
        df = _read_csv(p, pd, dtype=np.float64)
    except ValueError:
        return None
    return {str(name): df[name].to_numpy(dtype=float) for name in df.columns}


def write_log(path: str | Path, columns: dict[str, np.ndarray], sidecar: dict[str, Any] | None = None,
              decimals: dict[str, int] | None = None, compresslevel: int = 6) -> Path:
    """Write a drive log (CSV, gzip when the name ends in .gz) and its JSON sidecar.

    ``compresslevel`` 1 writes about three times faster for some 30 % more bytes
    (``rt analyze`` uses it for its estimates)."""
    import pandas as pd

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    df = pd.DataFrame(columns)
    rounding = {}
    for name in df.columns:
        if decimals and name in decimals:
            rounding[name] = decimals[name]
        elif name == "t_s":
            rounding[name] = 6
        elif name.endswith("_N"):
            rounding[name] = 1
        elif name.endswith("_m"):
            rounding[name] = 6
        elif name.endswith("_rad") or name.endswith("_radps"):
            rounding[name] = 6
        else:
            rounding[name] = 4
    df = df.round(rounding)
    comp = {"method": "gzip", "compresslevel": compresslevel} if p.name.endswith(".gz") else "infer"
    df.to_csv(p, index=False, na_rep="", compression=comp)
    if sidecar is not None:
        sidecar_path(p).write_text(json.dumps(_jsonable(sidecar), indent=2) + "\n")
    return p


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x
