"""Bus-load budget computed from the DBC, with worst-case bit stuffing.

Classic CAN, 11-bit identifier, ``n`` data bytes: the frame has 44 + 8n bits plus a
3-bit interframe space; of them 34 + 8n are subject to stuffing, and the worst case
inserts one stuff bit per 4 after the first (Davis, Burns, Bril, Lukkien, "Controller
Area Network (CAN) schedulability analysis: refuted, revisited and revised",
Real-Time Systems 35, 2007, eq. 3):

    C = 8n + 47 + floor((34 + 8n - 1) / 4)   bit times   (135 for 8 bytes)

``python -m rt.drivers.busload [dbc] [--bitrate 1000000]`` prints the table that
dbc/README.md carries.
"""
from __future__ import annotations

import argparse
import sys

from .codec import DEFAULT_DBC, Codec


def frame_bits_worst(dlc: int) -> int:
    return 8 * dlc + 47 + (34 + 8 * dlc - 1) // 4


def frame_bits_nominal(dlc: int) -> int:
    return 8 * dlc + 47


def budget(codec: Codec, bitrate: int = 1_000_000) -> list[dict]:
    rows = []
    for mc in sorted(codec.by_id.values(), key=lambda m: m.frame_id):
        hz = 1.0 / mc.cycle_s
        bits = frame_bits_worst(mc.dlc)
        rows.append({"id": mc.frame_id, "name": mc.name, "dlc": mc.dlc, "rate_hz": hz, "bits": bits,
                     "bps": bits * hz, "load": bits * hz / bitrate,
                     "load_nominal": frame_bits_nominal(mc.dlc) * hz / bitrate})
    return rows


def total_load(codec: Codec, bitrate: int = 1_000_000) -> float:
    return sum(r["load"] for r in budget(codec, bitrate))


def markdown(codec: Codec, bitrate: int = 1_000_000) -> str:
    rows = budget(codec, bitrate)
    out = [f"| ID | message | DLC | rate (Hz) | worst-case bits | kbit/s | load at {bitrate / 1e6:g} Mbit/s |",
           "|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| 0x{r['id']:03X} | {r['name']} | {r['dlc']} | {r['rate_hz']:g} | {r['bits']} | "
                   f"{r['bps'] / 1e3:.2f} | {100 * r['load']:.2f} % |")
    tot = sum(r["load"] for r in rows)
    nom = sum(r["load_nominal"] for r in rows)
    out.append(f"| | **total** | | | | {sum(r['bps'] for r in rows) / 1e3:.2f} | **{100 * tot:.2f} %** "
               f"(no stuffing: {100 * nom:.2f} %) |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rt.drivers.busload", description=__doc__.splitlines()[0])
    ap.add_argument("dbc", nargs="?", default=str(DEFAULT_DBC))
    ap.add_argument("--bitrate", type=int, default=1_000_000)
    a = ap.parse_args(argv)
    print(markdown(Codec(a.dbc), a.bitrate))
    return 0


if __name__ == "__main__":
    sys.exit(main())
