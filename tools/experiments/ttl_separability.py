#!/usr/bin/env python3
"""Study (issue 12, not a product path): can any warning rule meet the leads the product misses?

Issue 12 asks, on the same drives, for a ``warning`` at least 0.75 s before every lift and
no ``warning`` on any drive that lifts nothing.  ``trend`` misses some lifts; the studies
beside this one (per axle, the steering held, the quasi-steady gain) meet a few of them by
warning on drives that lift nothing.  This asks the question for every rule at once.

A rule here reads the monitor's signals at each instant, is *monotone* (a state at least as
severe in every signal is never judged safer) and warns once it has held for the debounce
(the product's ``enter_s``, 0.05 s).  The product's ``warning`` is such a rule: its LTR
threshold, and ``trend``'s predicted lift, which comes sooner as ``|ay|``, its rate away from
zero and the LTR / ay gain grow.  To warn 0.75 s before a lift, the rule must hold through a
run of 0.05 s that the lift drive passes through before then.  If some run of a drive that
must not warn *covers* it (each of its states at least as severe as some state of the lift's
run, in every signal), the rule holds through that run too, and warns there.  So a lift
each of whose runs is covered cannot be warned of 0.75 s ahead without a false warning, by
any such rule, with these signals.  A run left uncovered says only that some rule could
warn there; not that any sensible one would.

Signals, each oriented so that larger is more severe, from the product's monitor replayed
over the recordings of ``ttl_candidates.py`` (its 15 Hz force filter and 3 Hz rate filter):

* ``|LTR|``, overall, and the larger axle's ``|LTR|``;
* ``|ay|`` and its rate away from zero (positive while ``|ay|`` grows), and ``|ay'|``;
* ``|roll|`` (the estimator's body roll, the monitor's input);
* ``gain``: ``trend``'s LTR / ay, measured online;
* the speed (the log's; on the bus, VEHICLE_SPEED).  ``--without speed`` for rules that do
  not read it: issue 12's lane change that must not warn was driven at 80 km/h.

Each lift the rule scores (true |LTR| reaching 0.75) gets its window: from the first valid
step to 0.75 s before the lift, sampled every 10 ms (a run of 0.05 s is 6 samples).  The
drives that must not warn (true peak below 0.75) give every valid run.  Printed per lift:
the latest run no quiet run covers, and its last state, or that each is covered.
``--tolerance`` lets a quiet run cover within the signals' accuracy (:data:`TOLERANCE`).

    python tools/experiments/ttl_separability.py --out DIR [--seed N] [--tolerance] [--without SIGNAL ...]
        [--envelope-from OTHERDIR]

Measured at stop 36, on the study's seeds, seed 7 and seed 11: of the 20 lifts per seed set,
19 scored (one is never valid), 5 are covered throughout, with or without ``--tolerance``: the four
j-turns and the van's loaded fishhook.  ``--without speed gain --tolerance``: 8-9, also the
Defender's 80 km/h lane changes, the van's unloaded one and (seeds 1, 7) its loaded ramp.
The rest are uncovered at 0.75 s ahead, some by one signal only: room in principle.  The best
rule that room allows, fitted on the study's seeds (``--out SEED7DIR --seed 7 --tolerance
--envelope-from STUDYDIR``: warn once the last 0.05 s leave every quiet run there), has room
0.75 s ahead of 14 of seed 7's 20 lifts and warns on 25 of its 39 drives that must not warn.

``DIR`` is one ``ttl_candidates.py`` recorded (its pickles are reused, or recorded).
"""
from __future__ import annotations

import argparse
import json
import pathlib
import pickle
import sys
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from rt.stability.warnings import Level, StabilityMonitor
from rt.tools.experiments import ttl_candidates as T
from rt.tools.holdout.holdout import WARNING_LEAD_S as LEAD_S   # issue 12's warning lead

SIGNALS = ("|LTR|", "axle |LTR|", "|ay|", "ay rate out", "|ay rate|", "|roll|", "gain", "speed")
EVERY = 10                    # steps between samples (10 ms at 1 kHz)
#: ``--tolerance``: per signal, a difference the measurements here do not resolve.  The LTRs':
#: the normal-force map's accuracy (issue 12's 2 % of static per wheel, 0.02 of |LTR| when the
#: two sides' errors are opposite); ay's: a 2 % road cross-slope, or 1.1 degrees of IMU
#: mounting, puts 0.2 m/s^2 of gravity into it; the speed's: a 1 % tyre radius at 80 km/h.
#: The rates, the roll and the gain are taken as exact.
TOLERANCE = (0.02, 0.02, 0.2, 0.0, 0.0, 0.0, 0.0, 0.22)


class Tap(StabilityMonitor):
    """The product's monitor, keeping its filtered lateral acceleration, its rate and trend's gain after each step."""

    def step(self, *a):
        r = super().step(*a)
        r.ayf, r.day, r.gain = (getattr(self, k, 0.0) for k in ("_ayf", "_day", "_gain"))
        return r


def signals(data: dict) -> tuple[np.ndarray, np.ndarray]:
    """Per valid step (every :data:`EVERY`), the :data:`SIGNALS` and the step's log time."""
    rows, times = [], []
    t, speed = data["t"], data["speed_mps"]
    for k, r in T.steps(data, T.stability(), Tap):
        if k % EVERY or r.level == int(Level.INVALID):
            continue
        rows.append((abs(r.ltr), max(abs(r.ltr_front), abs(r.ltr_rear)), abs(r.ayf),
                     r.day if r.ayf >= 0 else -r.day, abs(r.day), abs(data["x"][k, 10]), r.gain, speed[k]))
        times.append(t[k])
    times = np.array(times)
    # runs (intervals) are consecutive samples: a recording whose monitor leaves INVALID and
    # comes back would join two stretches into one run (none of the study's do)
    if times.size > 1 and np.diff(times).max() > 1.5 * EVERY * (t[1] - t[0]):
        raise ValueError(f"{data['name']}: the monitor is valid in more than one stretch; runs would join them")
    return np.array(rows).reshape(-1, len(SIGNALS)), times


def load(path: str) -> dict:
    """One recording's signals, kind (``lift``, ``quiet`` or unscored) and window."""
    data = pickle.loads(pathlib.Path(path).read_bytes())
    s, t = signals(data)
    r = {"lift_s": data["lift_s"], "peak_ltr_true": data["peak_ltr"]}
    from rt.tools.holdout.holdout import NO_WARNING_BELOW_LTR, rollover_lift
    if rollover_lift(r):
        kind, keep = "lift", t <= data["lift_s"] - LEAD_S
    elif data["peak_ltr"] < NO_WARNING_BELOW_LTR:
        kind, keep = "quiet", np.ones(t.shape, dtype=bool)
    else:
        kind, keep = "unscored", np.zeros(t.shape, dtype=bool)
    return {"name": data["name"], "kind": kind, "s": s[keep], "t": t[keep], "lift_s": data["lift_s"]}


def intervals(s: np.ndarray, n: int) -> np.ndarray:
    """Every run of ``n`` consecutive samples of one drive, ``(len - n + 1, n, signals)``."""
    if s.shape[0] < n:
        return np.zeros((0, n, s.shape[1]))
    return np.lib.stride_tricks.sliding_window_view(s, n, axis=0).transpose(0, 2, 1)


def covers(J: np.ndarray, I: np.ndarray, tol) -> np.ndarray:
    """Per candidate run ``J[k]``: each of its states dominates some state of ``I`` (less ``tol``).

    Then a monotone rule true throughout ``I`` is true throughout ``J[k]``: a debounced warning
    the lift's run would raise, the quiet run raises too.
    """
    ge = np.all(J[:, :, None, :] >= I[None, None, :, :] - tol, axis=3)     # (k, y in J, x in I)
    return np.all(np.any(ge, axis=2), axis=1)


def latest_free(lift: np.ndarray, quiet: np.ndarray, tol, batch: int = 4096) -> int | None:
    """The latest run of the lift's window (``intervals``) that no run of a quiet drive covers,
    or ``None`` when each is covered.

    A quiet run can cover ``I`` only if its componentwise minimum is at least ``I``'s; those
    are tried, most severe first, until one covers it.
    """
    qmin = quiet.min(axis=1)
    order = np.argsort(-qmin.sum(axis=1))
    quiet, qmin = quiet[order], qmin[order]
    for i in range(lift.shape[0] - 1, -1, -1):
        I = lift[i]
        cand = np.flatnonzero(np.all(qmin >= I.min(axis=0) - tol, axis=1))
        if not any(covers(quiet[cand[b:b + batch]], I, tol).any() for b in range(0, cand.size, batch)):
            return i
    return None


CACHE = "ttl_separability_signals.pickle"       # the signals per recording, beside the recordings


def cached_signals(folder: pathlib.Path, paths: list[str], jobs: int) -> list[dict]:
    """:func:`load` for each recording in ``paths``, read once and kept in ``folder`` / :data:`CACHE`.

    An entry is reused only for the same recording (its size and time) replayed with the same
    ``[stability]`` defaults: a recording made again, or a default changed since, is read again.
    """
    cache = folder / CACHE
    have = pickle.loads(cache.read_bytes()) if cache.exists() else {}
    cfg = repr(T.stability())

    def key(p: str) -> tuple:
        st = pathlib.Path(p).stat()
        return pathlib.Path(p).stem, st.st_size, st.st_mtime_ns, cfg

    keys = {p: key(p) for p in paths}
    todo = [p for p in paths if keys[p] not in have]
    with ProcessPoolExecutor(jobs) as ex:
        for p, d in zip(todo, ex.map(load, todo)):
            have[keys[p]] = d
    if todo:
        # an older entry of a recording read again goes: --envelope-from reads every entry
        fresh = set(keys.values())
        stems = {k[0] for k in fresh}
        have = {k: d for k, d in have.items() if k in fresh or k[0] not in stems}
        cache.write_bytes(pickle.dumps(have))
    return [have[keys[p]] for p in paths]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    T.recording_args(ap)
    ap.add_argument("--without", nargs="*", default=[], choices=SIGNALS, metavar="SIGNAL",
                    help=f"signals left out, of: {', '.join(repr(n) for n in SIGNALS)}")
    ap.add_argument("--tolerance", action="store_true",
                    help=f"covered within the signals' accuracy ({', '.join(f'{n} {t:g}' for n, t in zip(SIGNALS, TOLERANCE))})")
    ap.add_argument("--debounce-s", type=float, default=T.stability().enter_s,
                    help="a rule must hold this long to warn (default: the product's enter_s, %(default)g s; "
                         "0: at one instant)")
    ap.add_argument("--envelope-from", metavar="DIR",
                    help="cover with the drives that must not warn of another recorded folder (one this study has "
                         "read): the best such rule fitted there, scored here on the lifts and on the drives that "
                         "must not warn (slow: each of those runs is tried)")
    a = ap.parse_args(argv)
    paths = T.record_all(a)
    drives = cached_signals(pathlib.Path(a.out), paths, a.jobs)
    fit = drives
    if a.envelope_from:
        cache = pathlib.Path(a.envelope_from, CACHE)
        if not cache.exists():
            ap.error(f"--envelope-from {a.envelope_from}: no {CACHE} there; run this study on that folder first")
        cfg = repr(T.stability())                    # read with the defaults this run replays
        fit = [d for k, d in pickle.loads(cache.read_bytes()).items() if k[-1] == cfg]
        if not any(d["kind"] == "quiet" for d in fit):
            ap.error(f"--envelope-from {a.envelope_from}: its {CACHE} holds no drive read with the current "
                     "[stability] defaults; run this study on that folder again")
    cols = [i for i, n in enumerate(SIGNALS) if n not in a.without]
    tol = np.asarray(TOLERANCE)[cols] if a.tolerance else 0.0
    n = 1 + round(a.debounce_s * 1000.0 / EVERY)
    quiet = np.concatenate([intervals(d["s"][:, cols], n) for d in fit if d["kind"] == "quiet"])
    print(f"signals: {', '.join(SIGNALS[i] for i in cols)}; {sum(d['kind'] == 'quiet' for d in fit)} drives "
          f"that must not warn{' of ' + a.envelope_from if a.envelope_from else ''}; runs of {n} samples "
          f"({a.debounce_s:g} s): {quiet.shape[0]} quiet" + ("; within the tolerance" if a.tolerance else ""), flush=True)
    out = []
    for d in drives:
        if d["kind"] != "lift":
            continue
        runs = intervals(d["s"][:, cols], n)
        row = {"drive": d["name"], "lift_s": d["lift_s"], "runs": int(runs.shape[0])}
        j = latest_free(runs, quiet, tol) if runs.shape[0] else None
        if j is not None:
            row["latest_free_s"] = round(float(d["t"][j + n - 1]), 2)
            row["latest_free"] = {SIGNALS[c]: round(float(runs[j, -1, i]), 3) for i, c in enumerate(cols)}
        out.append(row)
        print(f"{d['name']:40s} lift {d['lift_s']:8.3f}  {row['runs']:5d} runs"
              + (f"; latest free one ends {row['latest_free_s']} s ({row['lift_s'] - row['latest_free_s']:.2f} s ahead): "
                 f"{row['latest_free']}" if j is not None else ", each covered"), flush=True)
    if a.envelope_from:
        false = []
        for d in drives:
            runs = intervals(d["s"][:, cols], n)
            j = latest_free(runs, quiet, tol) if d["kind"] == "quiet" and runs.shape[0] else None
            if j is not None:
                false.append(f"{d['name']} ({d['t'][j + n - 1]:.2f} s)")
                print(f"{d['name']:40s} must not warn; a run from outside the envelope ends {d['t'][j + n - 1]:.2f} s",
                      flush=True)
        met = [r["drive"] for r in out if r.get("latest_free")]
        print(f"the envelope of {a.envelope_from}'s drives that must not warn: room 0.75 s ahead of {len(met)} of "
              f"{len(out)} lifts here; it warns on {len(false)} of the {sum(d['kind'] == 'quiet' for d in drives)} "
              f"drives here that must not: {', '.join(false)}")
        return 0
    pathlib.Path(a.out, "ttl_separability.json").write_text(json.dumps(out, indent=1))
    blind = [r["drive"] for r in out if r["runs"] and not r.get("latest_free")]
    print(f"{len(blind)} of {len(out)} lifts covered throughout: no monotone rule on these signals, debounced "
          f"{a.debounce_s:g} s, warns {LEAD_S} s ahead of them without warning on a drive that must not: "
          f"{', '.join(blind)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
