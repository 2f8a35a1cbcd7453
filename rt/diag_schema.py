"""Zenoh diagnostics payloads: versioned packed structs (the publisher and ``rt diag`` share this).

Every sample is ``HEADER`` + one body, little-endian::

    header  <2sBBIq   magic b"RT", schema version, kind, sequence number (per key),
                      controller time in ns since start (drive time; a time-scaled run
                      counts drive time)

Why packed structs: measured here for a 30-field message, ``struct.pack`` costs about
0.25 us, msgpack 1.5 us and stdlib json 8.7 us (issue 7; ``tools/bench/bench_diag.py``
measures it again).  At 50 Hz on the 1 kHz loop the struct keeps diagnostics below 1 %
of a tick.  Subscribers decode with :func:`decode`, which checks magic and version.

The status queryable answers JSON instead: it is asked rarely, by people.
"""
from __future__ import annotations

import re
import struct
from typing import Any

from .estimation.models import HfltmAero

__all__ = ["SCHEMA_VERSION", "KINDS", "encode", "decode", "KEYS", "HEADER", "field_codes"]

SCHEMA_VERSION = 5                # 2: health carries the NIS gated fraction and the model-adequacy flag;
                                  # 3: estimates carry the body-inertia terms (NaN when not estimated);
                                  # 4: and the strut friction (f_fl..f_rr, N);
                                  # 5: and the speed's pitch load transfer (k_aero), converged_mask 32 bits
HEADER = struct.Struct("<2sBBIq")
MAGIC = b"RT"

PARAMS = HfltmAero.params                # the most an estimator has (17); a smaller one sends NaN for the rest
CORNERS = ("fl", "fr", "rl", "rr")
GROUPS = ("STRUT_FL", "STRUT_FR", "STRUT_RL", "STRUT_RR", "IMU_MOTION", "IMU_AUX", "VEHICLE_SPEED")

#: kind id -> (key suffix, field names, struct format of the body)
KINDS: dict[int, tuple[str, tuple[str, ...], str]] = {
    1: ("estimates",
        tuple(f"{p}_mean" for p in PARAMS) + tuple(f"{p}_std" for p in PARAMS)
        + ("sprung_mass_kg", "a_m", "l_m", "sprung_mass_std_kg", "a_std_m", "l_std_m", "converged_mask", "valid",
           "frozen", "resets", "nis"),
        f"<{2 * len(PARAMS)}f6fIBBHf"),
    2: ("normal_forces",
        tuple(f"fz_{c}_N" for c in CORNERS) + tuple(f"fz_std_{c}_N" for c in CORNERS)
        + tuple(f"static_{c}_N" for c in CORNERS) + ("valid_mask",),
        "<12fB"),
    3: ("stability",
        ("ltr", "ltr_front", "ltr_rear", "ssf", "threshold_g", "threshold_low_g", "margin")
        + tuple(f"ttl_{c}_s" for c in CORNERS) + ("min_load_frac", "level", "traction_mask"),
        "<12fBB"),
    4: ("timing",
        ("ticks", "overruns", "skipped_ticks", "lateness_p50_us", "lateness_p99_us", "lateness_max_us",
         "compute_p50_us", "compute_p99_us", "compute_max_us", "cpu_percent", "window_ticks"),
        "<QII7fI"),
    5: ("health",
        ("stale_mask",) + tuple(f"{g.lower()}_{k}" for g in GROUPS for k in ("ok", "rejected", "invalid_events"))
        + ("rx_frames", "tx_frames", "tx_dropped", "rx_error_frames", "rx_bus_off", "bus_down_events", "reconnects",
           "unknown_ids", "diag_put_errors", "diag_slow_puts", "estimator_resets", "frozen_ticks",
           "nis_gated_frac", "model_inadequate"),
        "<B" + "IIH" * len(GROUPS) + "12IfB"),
}
_BODY = {k: struct.Struct(v[2]) for k, v in KINDS.items()}
KEYS = {v[0]: k for k, v in KINDS.items()}
for _k, (_name, _fields, _fmt) in KINDS.items():
    assert len(_fields) == len(_BODY[_k].unpack(bytes(_BODY[_k].size))), _name


def field_codes(kind: int) -> str:
    """The body's struct codes, one per field ("18f6fH..." -> "ffff...H...")."""
    return "".join(c * int(n or 1) for n, c in re.findall(r"(\d*)([a-zA-Z])", KINDS[kind][2][1:]))


def encode(kind: int, seq: int, t_ns: int, values) -> bytes:
    return HEADER.pack(MAGIC, SCHEMA_VERSION, kind, seq & 0xFFFFFFFF, t_ns) + _BODY[kind].pack(*values)


def decode(payload: bytes) -> dict[str, Any]:
    """A sample as a dict with ``kind``, ``seq``, ``t_s`` and its fields; ValueError if not ours."""
    if len(payload) < HEADER.size:
        raise ValueError(f"payload of {len(payload)} bytes is shorter than the {HEADER.size}-byte header")
    magic, ver, kind, seq, t_ns = HEADER.unpack_from(payload)
    if magic != MAGIC:
        raise ValueError(f"not an rt diagnostics payload (magic {magic!r})")
    if ver != SCHEMA_VERSION:
        raise ValueError(f"schema version {ver}, this rt reads {SCHEMA_VERSION}")
    if kind not in KINDS:
        raise ValueError(f"unknown kind {kind}")
    name, fields, _ = KINDS[kind]
    body = _BODY[kind]
    if len(payload) != HEADER.size + body.size:
        raise ValueError(f"{name}: {len(payload)} bytes, expected {HEADER.size + body.size}")
    out: dict[str, Any] = {"kind": name, "seq": seq, "t_s": t_ns * 1e-9}
    out.update(zip(fields, body.unpack_from(payload, HEADER.size)))
    return out
