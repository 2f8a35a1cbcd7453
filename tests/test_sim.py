"""Simulator: static balance, sign conventions, wheel lift, determinism, independence, config."""
import ast
import dataclasses
import pathlib

import numpy as np
import pytest

from rt.tools.sim.maneuvers import MANEUVERS, Maneuver
from rt.tools.sim.simulator import simulate
from rt.tools.sim.vehicle import G, load_vehicle

ROOT = pathlib.Path(__file__).resolve().parents[1]
C4 = ("fl", "fr", "rl", "rr")


def _still(duration_s=2.0):
    return Maneuver(name="still", duration_s=duration_s, speed_ref=lambda t, s: 0.0, steer=lambda t, s: 0.0)


def test_standing_still_is_in_static_balance():
    v = load_vehicle()
    res = simulate(dataclasses.replace(v, sensors=dataclasses.replace(v.sensors, strut_force_noise_N=0.0,
                                                                      strut_force_quant_N=0.0)), _still())
    c = res.columns
    F = np.column_stack([c[f"strut_force_{k}_N"] for k in C4])[-100:].mean(axis=0)
    T = np.column_stack([c[f"true_tire_fz_{k}_N"] for k in C4])[-100:].mean(axis=0)
    assert F.sum() == pytest.approx(v.sprung_mass_kg * G, rel=1e-3)
    assert T.sum() == pytest.approx(v.total_mass_kg * G, rel=1e-3)
    # front/rear split of the sprung weight follows the CG: a = L (F_rl + F_rr) / sum
    assert (F[2] + F[3]) / F.sum() * v.wheelbase_m == pytest.approx(v.a_m, abs=1e-3)


def test_left_turn_rolls_positive_and_unloads_the_left_wheels():
    res = simulate(load_vehicle(), MANEUVERS["constant-radius-ccw"](seed=1, duration_s=40.0))
    c = res.columns
    late = slice(-2000, None)
    assert c["ay_mps2"][late].mean() > 1.0
    assert c["true_roll_rad"][late].mean() > 0.0                 # ISO: left side up in a left turn
    assert c["true_tire_fz_fl_N"][late].mean() < c["true_tire_fz_fr_N"][late].mean()
    assert c["strut_force_rl_N"][late].mean() < c["strut_force_rr_N"][late].mean()


def test_fishhook_lifts_wheels_and_records_when():
    res = simulate(load_vehicle(), MANEUVERS["fishhook"](seed=1))
    lifted = {k: t for k, t in res.lift_times_s.items() if t is not None}
    assert lifted and res.stopped_early
    k, t = min(lifted.items(), key=lambda kv: kv[1])
    i = np.searchsorted(res.columns["t_s"], t)
    assert res.columns[f"true_tire_fz_{k}_N"][i] == 0.0
    assert res.sidecar["truth"]["wheel_lift_s"][k] == t


def test_hard_suspension_rolls_less():
    m = MANEUVERS["constant-radius-ccw"](seed=1, duration_s=40.0)
    soft = simulate(load_vehicle(suspension="soft"), m).columns["true_roll_rad"][-2000:].mean()
    hard = simulate(load_vehicle(suspension="hard"), m).columns["true_roll_rad"][-2000:].mean()
    assert 0 < hard < 0.8 * soft


def test_same_seed_same_drive_other_seed_other_noise():
    m = MANEUVERS["sine-sweep"](seed=1, duration_s=2.0)
    a = simulate(load_vehicle(), m, seed=4).columns
    b = simulate(load_vehicle(), m, seed=4).columns
    c = simulate(load_vehicle(), m, seed=5).columns
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert not np.array_equal(a["strut_force_fl_N"], c["strut_force_fl_N"])


def test_payload_step_shows_in_truth_and_in_strut_forces():
    v = dataclasses.replace(load_vehicle(), payload_kg=150.0, payload_time_s=1.0)
    res = simulate(v, _still(3.0))
    c = res.columns
    assert c["true_sprung_mass_kg"][0] == v.sprung_mass_kg and c["true_sprung_mass_kg"][-1] == v.sprung_mass_kg + 150
    F = np.column_stack([c[f"strut_force_{k}_N"] for k in C4]).sum(axis=1)
    assert F[-200:].mean() - F[:500].mean() == pytest.approx(150 * G, rel=0.03)
    assert res.sidecar["truth"]["after_payload"]["sprung_mass_kg"] == v.sprung_mass_kg + 150


def test_each_struts_friction_truth_is_its_own_and_what_the_load_cell_misses():
    """Every corner's true friction is logged (issue 17 scores the friction estimates per
    corner): Coulomb at the configured level, 1 + asym times more in compression, and it is
    the force the strut exerts that its load cell does not read, so the body's heave balance
    closes only with it."""
    from rt.tools.sim.maneuvers import Road

    v = load_vehicle()
    sp = v.suspension
    quiet = dataclasses.replace(v, sensors=dataclasses.replace(
        v.sensors, strut_force_noise_N=0.0, strut_force_quant_N=0.0, accel_noise_mps2=0.0, accel_bias_mps2=0.0))
    # straight at a steady 15 m/s over a rough road: the struts move, no lateral force, and the
    # longitudinal one (rolling resistance, drag) is nearly constant
    m = Maneuver(name="rough", duration_s=4.0, speed_ref=lambda t, s: 15.0, steer=lambda t, s: 0.0,
                 road=Road(80.0, "C", seed=3), initial_speed_mps=15.0)
    c = simulate(quiet, m, seed=3).columns
    fr = np.column_stack([c[f"true_strut_friction_{k}_N"] for k in C4])
    for i in range(4):
        assert fr[:, i].max() == pytest.approx(sp.friction_N * (1 + sp.friction_asym), rel=0.02)
        assert fr[:, i].min() == pytest.approx(-sp.friction_N, rel=0.02)
    assert not np.allclose(fr[:, 0], fr[:, 1], atol=1.0) and not np.allclose(fr[:, 0], fr[:, 2], atol=1.0)
    # heave balance of the sprung body, m az = sum of the struts' forces (az: the specific force
    # at the strut tops, their mean the CG's); the bump stops are not reached on this road
    F = np.column_stack([c[f"strut_force_{k}_N"] for k in C4]).sum(axis=1)
    Ff = fr.sum(axis=1)
    az = np.column_stack([c[f"az_body_{k}_mps2"] for k in C4]).mean(axis=1)
    late = c["t_s"] > 1.5                                       # past the road's fade-in
    with_friction = np.std((F + Ff - v.sprung_mass_kg * az)[late])
    without = np.std((F - v.sprung_mass_kg * az)[late])
    assert with_friction < 0.2 * without, (with_friction, without)


def test_simulator_never_uses_the_estimator_models():
    from test_architecture import imported_modules

    files = sorted((ROOT / "tools" / "sim").glob("*.py"))
    assert files
    for path in files:
        # relative imports resolved too: tools/ is installed as rt.tools, so ``from ...estimation``
        # in rt/tools/sim/x.py is rt.estimation
        for lineno, name in imported_modules(path, ROOT / "tools", "rt.tools"):
            assert not name.startswith("rt.estimation"), f"{path.name}:{lineno} imports {name}"


def test_vehicle_toml_overrides_and_errors(tmp_path):
    good = tmp_path / "v.toml"
    good.write_text("[vehicle]\nsprung_mass_kg = 2100\n[vehicle.suspension]\nfriction_N = 50\n")
    v = load_vehicle(good)
    assert v.sprung_mass_kg == 2100 and v.suspension.friction_N == 50
    bad = tmp_path / "bad.toml"
    bad.write_text("[vehicle]\nsprung_mas_kg = 2100\n")
    with pytest.raises(ValueError, match="unknown key 'sprung_mas_kg'"):
        load_vehicle(bad)
    bad.write_text("[vehicle]\ntrack_m = 9\n")
    with pytest.raises(ValueError, match="track_m = 9.0 is out of range"):
        load_vehicle(bad)
    bad.write_text("[vehicle\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_vehicle(bad)


@pytest.mark.parametrize("name", sorted(MANEUVERS))
def test_every_maneuver_runs_briefly(name):
    res = simulate(load_vehicle(), MANEUVERS[name](seed=2, duration_s=1.0))
    c = res.columns
    assert c["t_s"].size >= 900 or res.stopped_early
    for k in ("strut_force_fl_N", "ax_mps2", "ay_mps2", "true_tire_fz_rr_N"):
        assert np.all(np.isfinite(c[k]))


@pytest.mark.parametrize("preset", ["defender", "van"])
def test_the_descriptions_drag_arm_is_the_load_the_simulator_moves_to_the_rear(preset):
    """The sidecar's aero_cda_m2 and aero_pitch_arm_m (the estimator's speed term, k_aero =
    rho/2 Cd A arm / L) describe what the simulator does: at a steady 22 m/s on a smooth straight
    road, the drag moves k v^2 of load from the front struts to the rear ones (the same drive with
    the drag removed is the reference; the same seed, so the same sensor noise).  What the struts
    gain in all (the anti-dive link's vertical share of the drive force: 48 N on the front-driven
    van, 6 N on the Defender) is not part of the term, and stays small."""
    from rt.config import vehicle_from_sidecar
    from rt.tools.sim.vehicle import PRESETS

    veh = PRESETS[preset]
    man = lambda: MANEUVERS["ramp-to-lift"](seed=3, duration_s=3.0)        # noqa: E731  (straight for 3 s)
    runs = [simulate(v, man(), seed=3) for v in (veh, dataclasses.replace(veh, aero_cda_m2=0.0))]
    late = runs[0].columns["t_s"] >= 2.0
    axle = []
    for r in runs:
        F = np.column_stack([r.columns[f"strut_force_{c}_N"] for c in ("fl", "fr", "rl", "rr")])[late]
        axle.append((F[:, 0:2].sum(axis=1).mean(), F[:, 2:4].sum(axis=1).mean()))
    front, rear = axle[0][0] - axle[1][0], axle[0][1] - axle[1][1]
    v = float(runs[0].columns["speed_mps"][late].mean())
    k = vehicle_from_sidecar(runs[0].sidecar).aero_pitch_k()
    assert k > 0.1
    assert (rear - front) / 2 == pytest.approx(k * v * v, rel=0.05), (front, rear, k * v * v)
    assert abs(rear + front) < 0.4 * k * v * v, (front, rear)
