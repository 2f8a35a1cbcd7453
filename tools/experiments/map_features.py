#!/usr/bin/env python3
"""Study (issue 12, not a product path): would one more fitted feature carry the lap's missing term?

Fitted on a dynamic lap with ``yaw_acc`` free, the map's yaw-acceleration coefficient falls to
half its described value: the lap's residual follows speed x yaw acceleration.  This fits the
map as ``rt calibrate`` does (``yaw_acc`` held) on the lap of ``--seed``, plus one candidate
column fitted freely alongside the excited features, and scores it on seven other manoeuvres of
the same seed, unloaded and +250 kg, up to the first lift (``rt calibrate``'s sample grid, a
5 s warm-up).  Candidates, each times the wheel's lateral sign:

* ``none``: the map as shipped;
* ``vr``: speed x yaw acceleration (speed from the simulator's ``speed_mps``: the DBC carries none);
* ``jerk``: the IMU's ay low-passed at 5 Hz and differentiated (needs no speed);
* ``v_r``: speed x yaw rate (a control: about ay in steady turning).

Prints the worst wheel over the scored drives per candidate (README, Stability):

    python tools/experiments/map_features.py --vehicle defender --seed 3
"""
from __future__ import annotations

import argparse

import numpy as np
from scipy.signal import butter, lfilter

from rt.config import ControllerConfig, vehicle_from_sidecar
from rt.stability.mapping import FEATURES, SIGN_Y
from rt.tools.calibrate import calibrate as cal
from rt.tools.holdout import holdout as ho

CANDIDATES = ("none", "vr", "jerk", "v_r")
FEATURE_YAW = FEATURES.index("yaw_acc")


def candidate_columns(log, tt: np.ndarray, X: np.ndarray) -> dict[str, np.ndarray]:
    t = log.t_s
    idx = np.searchsorted(t, tt)
    v = log.columns["speed_mps"][idx]
    b, a = butter(2, 5.0 / (0.5 / float(np.median(np.diff(t)))))
    jerk = np.gradient(lfilter(b, a, np.nan_to_num(log.columns["ay_mps2"])), t)
    return {"vr": v * X[:, 0, FEATURE_YAW], "jerk": jerk[idx],
            "v_r": v * np.nan_to_num(log.columns["yaw_rate_radps"])[idx]}



def augment(X: np.ndarray, q: np.ndarray | None) -> np.ndarray:
    if q is None:
        return X
    return np.concatenate([X, (SIGN_Y[None, :] * q[:, None])[:, :, None]], axis=2)


def fit_with(X: np.ndarray, Y: np.ndarray, prior: np.ndarray, q: np.ndarray | None) -> np.ndarray:
    """rt calibrate's fit; with a candidate, refit its excited features and the candidate together."""
    f0 = cal.fit(X, Y, prior)
    if q is None:
        return f0.coef
    Xa = augment(X, q)
    coef = np.concatenate([prior, np.zeros((4, 1))], axis=1)
    s2 = cal.NOISE_N ** 2 * cal.CORR_SAMPLES
    for i in range(4):
        ex = np.append(f0.excited[i], True)
        tau = np.append(cal.prior_std(prior[i]), 1e9)
        r = Y[:, i] - Xa[:, i, :] @ coef[i]
        B = Xa[:, i, ex]
        coef[i, ex] += np.linalg.solve(B.T @ B / s2 + np.diag(1 / tau[ex] ** 2), B.T @ r / s2)
    return coef


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--vehicle", default="defender", choices=("defender", "saloon", "van"))
    p.add_argument("--seed", type=int, default=3, help="seed of the lap and of the scored drives (default 3)")
    args = p.parse_args(argv)
    cal.WARMUP_S = 5.0                      # the short manoeuvres (a fishhook) lift within 10 s
    train = ho._log(args.vehicle, "dynamic-lap", args.seed, False)
    desc = ControllerConfig(vehicle=vehicle_from_sidecar(train.sidecar))
    X, Y, S, tt, _ = cal.collect(train, desc)
    cols = candidate_columns(train, tt, X)
    prior = np.asarray(desc.mapping.coef)
    drives = []
    for m in (m for m, _ in ho.DRIVES if m not in ("dynamic-lap", "urban", "rural")):
        for loaded in (False, True):
            log = ho._log(args.vehicle, m, args.seed, loaded)
            Xd, Yd, Sd, td, _ = cal.collect(log, desc)
            lifts = [x for x in (log.truth().get("wheel_lift_s") or {}).values() if x is not None]
            keep = td < (min(lifts) if lifts else np.inf)
            drives.append((m + (" +250 kg" if loaded else ""), Xd[keep], Yd[keep], Sd[keep],
                           {k: v[keep] for k, v in candidate_columns(log, td, Xd).items()}))
            print(f"  scored {drives[-1][0]}", flush=True)
    for cand in CANDIDATES:
        coef = fit_with(X, Y, prior, None if cand == "none" else cols[cand])
        worst = sorted(((float(cal.errors(augment(Xd, None if cand == "none" else Ed[cand]), Yd, Sd, coef)
                                ["rms_pct_static"].max()), name) for name, Xd, Yd, Sd, Ed in drives), reverse=True)
        extra = "" if cand == "none" else f"; its coefficients {np.round(coef[:, -1], 1).tolist()}"
        print(f"{args.vehicle} seed {args.seed} {cand:5s}: worst wheel {worst[0][0]:.2f} % ({worst[0][1]}), "
              f"next {worst[1][0]:.2f} % ({worst[1][1]}){extra}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
