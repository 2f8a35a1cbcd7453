"""Drive-log format: round trip, empty cells, and errors that name the file, column and line."""
import gzip
import json

import numpy as np
import pytest

from rt.logio import REQUIRED, LogError, read_log, sidecar_path, write_log


def _cols(n=5):
    cols = {name: np.arange(n, dtype=float) + i for i, name in enumerate(REQUIRED)}
    cols["t_s"] = np.arange(n) * 0.001
    cols["speed_mps"] = np.array([1.0, np.nan, 2.0, np.nan, 3.0])[:n]
    return cols


def test_round_trip_keeps_empty_cells_empty(tmp_path):
    p = write_log(tmp_path / "d.csv.gz", _cols(), {"vehicle": {"wheelbase_m": 2.79}})
    assert sidecar_path(p).name == "d.json"
    with gzip.open(p, "rt") as fh:
        lines = fh.read().splitlines()
    assert lines[2].split(",")[-1] == ""                  # written as an empty cell, not 0 or nan
    log = read_log(p)
    assert np.isnan(log.columns["speed_mps"][1]) and log.columns["speed_mps"][2] == 2.0
    assert log.sidecar["vehicle"]["wheelbase_m"] == 2.79
    np.testing.assert_allclose(log.t_s, np.arange(5) * 0.001)


def test_missing_required_column_is_named(tmp_path):
    cols = _cols()
    del cols["ay_mps2"]
    p = write_log(tmp_path / "d.csv", cols)
    with pytest.raises(LogError, match=r"d\.csv: missing required column\(s\) ay_mps2"):
        read_log(p)


def test_malformed_cell_names_column_and_line(tmp_path):
    p = write_log(tmp_path / "d.csv", _cols())
    text = p.read_text().splitlines()
    parts = text[3].split(",")
    parts[2] = "12x"
    text[3] = ",".join(parts)
    p.write_text("\n".join(text) + "\n")
    name = text[0].split(",")[2]
    with pytest.raises(LogError, match=rf"column '{name}', line 4: '12x' is not a number"):
        read_log(p)


def test_time_must_increase(tmp_path):
    cols = _cols()
    cols["t_s"][3] = cols["t_s"][2]
    p = write_log(tmp_path / "d.csv", cols)
    with pytest.raises(LogError, match="line 5: .*does not increase"):
        read_log(p)


def test_bad_sidecar_and_missing_file(tmp_path):
    p = write_log(tmp_path / "d.csv", _cols())
    sidecar_path(p).write_text("{not json")
    with pytest.raises(LogError, match="sidecar is not valid JSON"):
        read_log(p)
    with pytest.raises(LogError, match="no such file"):
        read_log(tmp_path / "none.csv")
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(LogError, match="empty file"):
        read_log(tmp_path / "empty.csv")


def test_extra_columns_and_any_order_are_fine(tmp_path):
    cols = dict(reversed(list(_cols().items())))
    cols["my_channel"] = np.ones(5)
    log = read_log(write_log(tmp_path / "d.csv", cols))
    assert "my_channel" in log.columns and log.n_rows == 5
    json.dumps(log.sidecar)
