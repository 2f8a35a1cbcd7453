"""The fleet history on disk: every vehicle's diagnostics streams as a Parquet dataset (issue 16).

Layout (Hive partitioning, what pandas, DuckDB, Spark and Dask read as columns)::

    DIR/<stream>/vehicle=<id>/date=<YYYY-MM-DD>/part-<n>.parquet

``<stream>`` is a diagnostics kind (``estimates``, ``normal_forces``, ``stability``,
``timing``, ``health``: ``rt/diag_schema.py``).  Columns of every file: ``seq`` (the
publisher's sequence number for that key, uint32), ``t_s`` (controller time, s),
``recv_unix_s`` (the recorder's clock when it arrived), then the stream's fields with the
struct's types (``f`` float32, ``B H I Q`` unsigned integers); ``vehicle`` and ``date`` (the
recorder's UTC day) come from the path.

Rules:

* rows are buffered per (stream, vehicle, day) and written as one file when the buffer
  holds ``batch_rows`` rows or is ``batch_s`` old, and at exit; a file is written to a
  temporary name and renamed, so a reader never sees half a file and a killed recorder
  loses at most the batch it was holding (per buffer);
* a restarted recorder continues the part numbering of what is on disk (resume), never
  overwriting;
* what DROP loses on the way (Zenoh's congestion control) shows as gaps in ``seq``:
  :func:`gaps` counts them.
"""
from __future__ import annotations

import os
import re
import time
from pathlib import Path

__all__ = ["Recorder", "gaps", "STREAMS"]

STREAMS = ("estimates", "normal_forces", "stability", "timing", "health")
_PART = re.compile(r"part-(\d+)\.parquet$")


def _schema(kind: int):
    import pyarrow as pa

    from rt.diag_schema import KINDS, field_codes

    types = {"f": pa.float32(), "d": pa.float64(), "B": pa.uint8(), "H": pa.uint16(), "I": pa.uint32(),
             "Q": pa.uint64(), "q": pa.int64()}
    fields = [pa.field("seq", pa.uint32()), pa.field("t_s", pa.float64()), pa.field("recv_unix_s", pa.float64())]
    fields += [pa.field(n, types[c]) for n, c in zip(KINDS[kind][1], field_codes(kind))]
    return pa.schema(fields)


class Recorder:
    def __init__(self, root: str | Path, batch_rows: int = 5000, batch_s: float = 2.0) -> None:
        if batch_rows < 1 or not batch_s > 0:
            raise ValueError(f"batch_rows {batch_rows} must be >= 1 and batch_s {batch_s} > 0")
        self.root = Path(root)
        self.batch_rows, self.batch_s = batch_rows, batch_s
        self._buf: dict[tuple[str, str, str], list[dict]] = {}
        self._born: dict[tuple[str, str, str], float] = {}
        self._next_part: dict[Path, int] = {}
        self._schemas: dict[str, object] = {}
        self.rows_written = self.files_written = self.rows_received = 0

    def _dir(self, stream: str, vehicle: str, day: str) -> Path:
        return self.root / stream / f"vehicle={vehicle}" / f"date={day}"

    def _part(self, d: Path) -> int:
        n = self._next_part.get(d)
        if n is None:                       # resume: after the highest part already there
            have = [int(m.group(1)) for p in d.glob("part-*.parquet") if (m := _PART.search(p.name))]
            n = max(have) + 1 if have else 0
        self._next_part[d] = n + 1
        return n

    def add(self, vehicle: str, decoded: dict, recv_unix_s: float, now: float | None = None) -> None:
        """One decoded sample (rt.diag_schema.decode) of ``vehicle``."""
        now = time.monotonic() if now is None else now
        day = time.strftime("%Y-%m-%d", time.gmtime(recv_unix_s))
        key = (decoded["kind"], vehicle, day)
        row = {k: v for k, v in decoded.items() if k not in ("kind", "key", "vehicle")}
        row["recv_unix_s"] = recv_unix_s
        buf = self._buf.setdefault(key, [])
        if not buf:
            self._born[key] = now
        buf.append(row)
        self.rows_received += 1
        if len(buf) >= self.batch_rows:
            self._flush(key)

    def tick(self, now: float | None = None) -> None:
        """Write the buffers older than ``batch_s``."""
        now = time.monotonic() if now is None else now
        for key in [k for k, b in self._buf.items() if b and now - self._born[k] >= self.batch_s]:
            self._flush(key)

    def close(self) -> None:
        for key in [k for k, b in self._buf.items() if b]:
            self._flush(key)

    def _flush(self, key) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        from rt.diag_schema import KEYS

        stream, vehicle, day = key
        rows, self._buf[key] = self._buf[key], []
        schema = self._schemas.get(stream)
        if schema is None:
            schema = self._schemas[stream] = _schema(KEYS[stream])
        cols = {f.name: [r.get(f.name) for r in rows] for f in schema}
        table = pa.table(cols, schema=schema)
        d = self._dir(stream, vehicle, day)
        d.mkdir(parents=True, exist_ok=True)
        final = d / f"part-{self._part(d):06d}.parquet"
        tmp = d / f".{final.name}.tmp"
        pq.write_table(table, tmp)
        os.replace(tmp, final)              # a reader (or a crash) never sees half a file
        self.rows_written += len(rows)
        self.files_written += 1


def gaps(seqs) -> int:
    """Sequence numbers missing between the first and the last of one key's samples."""
    s = sorted(set(int(x) for x in seqs))
    return (s[-1] - s[0] + 1 - len(s)) if s else 0
