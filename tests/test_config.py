"""Config fails closed: an unknown key in any section is an error naming it, its section and the nearest key."""
import pytest

from rt.config import ConfigError, load_config, vehicle_from_sidecar
from rt.resources import example_config

TYPOS = [
    ("[vehicle]\nwheel_base_m = 3.6\n", "vehicle.wheel_base_m", "wheelbase_m"),
    ("[estimator]\nmeas_vr = 10\n", "estimator.meas_vr", "meas_var"),
    ("[stability]\nwarning_lt = 0.7\n", "stability.warning_lt", "warning_ltr"),
    ("[calibration]\nsorce = 'x'\n", "calibration.sorce", "source"),
    ("[bus]\nchanel = 'can0'\n", "bus.chanel", "channel"),
    ("[loop]\nrate_hx = 100\n", "loop.rate_hx", "rate_hz"),
    ("[diagnostics]\nvehicle = 'x'\n", "diagnostics.vehicle", "vehicle_id"),
]


@pytest.mark.parametrize("text, key, near", TYPOS, ids=[t[1] for t in TYPOS])
def test_a_misspelt_key_in_any_section_is_an_error_with_the_nearest_key(tmp_path, text, key, near):
    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert f"{key}: unknown key" in msg and f"did you mean '{near}'?" in msg, msg


def test_wheelbase_typo_no_longer_loads_the_default_silently(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[vehicle]\nwheelbase_m = 3.6\n")
    assert load_config(p).vehicle.wheelbase_m == 3.6
    p.write_text("[vehicle]\nwheel_base_m = 3.6\n")
    with pytest.raises(ConfigError, match="wheelbase_m"):
        load_config(p)


def test_a_misspelt_section_or_coefficient_names_the_nearest(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[diagnostic]\nenabled = true\n")
    with pytest.raises(ConfigError, match=r"unknown section \[diagnostic\] \(did you mean \[diagnostics\]\?"):
        load_config(p)
    text = example_config("defender110").read_text().replace("\nsf_own = ", "\nsf_onw = ", 1)
    p.write_text(text)
    with pytest.raises(ConfigError, match=r"calibration.fl: unknown coefficient\(s\) sf_onw \(did you mean 'sf_own'\?\)"):
        load_config(p)


def test_a_sidecar_may_carry_the_simulators_own_vehicle_keys():
    v = vehicle_from_sidecar({"vehicle": {"wheelbase_m": 2.9, "suspension_spring_track_m": 1.2}})
    assert v.wheelbase_m == 2.9


def test_the_gil_switch_interval_is_set_from_loop_config():
    import sys

    from rt.config import LoopConfig
    from rt.runtime import apply_realtime

    before = sys.getswitchinterval()
    try:
        rep = apply_realtime(LoopConfig(gil_switch_us=250.0, gc_freeze=False))
        assert abs(sys.getswitchinterval() - 250e-6) < 1e-9 and rep["gil_switch"] == "250 us"
    finally:
        sys.setswitchinterval(before)
    with pytest.raises(ConfigError, match="gil_switch_us"):
        LoopConfig(gil_switch_us=1.0).validate()


def test_body_inertia_is_on_for_the_shipped_filter_and_a_nine_value_vector_still_loads(tmp_path):
    """[estimator] body_inertia, strut_friction and aero_pitch: true by default in sqrt mode (17
    parameters), false in seed mode; body_inertia = false turns the friction off with it (its model
    has both), strut_friction = false the speed's term, and asking for friction without the inertia
    terms, or the speed's term without the friction, is an error; a per-parameter vector of
    HFLTM's nine or HfltmInertia's twelve (a config written before the terms) keeps the added
    terms' defaults; any other length, or a non-boolean, is an error naming the key."""
    from rt.config import ControllerConfig
    from rt.pipeline import Pipeline

    p = tmp_path / "c.toml"
    p.write_text("")
    assert load_config(p).estimator.n_params == 17 and ControllerConfig().estimator.n_params == 17
    p.write_text("[estimator]\nmode = 'seed'\n")
    assert load_config(p).estimator.n_params == 9
    p.write_text("[estimator]\nbody_inertia = false\n")
    cfg = load_config(p)
    assert cfg.estimator.n_params == 9 and Pipeline(cfg, backend="numpy").model.params[-1] == "h_pr"
    p.write_text("[estimator]\nstrut_friction = false\n")
    cfg = load_config(p)
    assert cfg.estimator.n_params == 12 and Pipeline(cfg, backend="numpy").model.params[-1] == "q_pitch"
    p.write_text("[estimator]\nbody_inertia = false\nstrut_friction = true\n")
    with pytest.raises(ConfigError, match="strut_friction = true needs body_inertia = true"):
        load_config(p)
    p.write_text("[estimator]\naero_pitch = false\n")
    cfg = load_config(p)
    assert cfg.estimator.n_params == 16 and Pipeline(cfg, backend="numpy").model.params[-1] == "f_rr"
    p.write_text("[estimator]\nstrut_friction = false\naero_pitch = true\n")
    with pytest.raises(ConfigError, match="aero_pitch = true needs strut_friction = true"):
        load_config(p)
    p.write_text("[estimator]\naero_pitch = 'yes'\n")
    with pytest.raises(ConfigError, match="estimator.aero_pitch = 'yes': must be true or false"):
        load_config(p)
    p.write_text("[estimator]\nprior_std = [30.0, 30.0, 30.0, 30.0, 0.3, 0.3, 0.3, 0.3, 0.3]\n")
    cfg = load_config(p)
    assert cfg.estimator.prior_std == (30.0,) * 4 + (0.3,) * 5 + (100.0,) * 7 + (0.01,)
    assert Pipeline(cfg, backend="numpy").model.params[-1] == "k_aero"
    p.write_text("[estimator]\nprior_std = [30.0, 30.0, 30.0, 30.0, 0.3, 0.3, 0.3, 0.3, 0.3, 50, 50, 50]\n")
    assert load_config(p).estimator.prior_std[9:] == (50.0,) * 3 + (100.0,) * 4 + (0.01,)
    p.write_text("[estimator]\nprior_std = [30.0, 30.0, 30.0]\n")
    with pytest.raises(ConfigError, match="estimator: prior_std: expected 17 values, got 3"):
        load_config(p)
    p.write_text("[estimator]\nbody_inertia = 1\n")
    with pytest.raises(ConfigError, match="estimator.body_inertia = 1: must be true or false"):
        load_config(p)
    p.write_text("[estimator]\nstrut_friction = 'yes'\n")
    with pytest.raises(ConfigError, match="estimator.strut_friction = 'yes': must be true or false"):
        load_config(p)
    p.write_text("[estimator]\nbody_inertai = true\n")
    with pytest.raises(ConfigError, match="did you mean 'body_inertia'"):
        load_config(p)
    p.write_text("[estimator]\nstrut_fricton = true\n")
    with pytest.raises(ConfigError, match="did you mean 'strut_friction'"):
        load_config(p)
    p.write_text("[estimator]\naero_pich = true\n")
    with pytest.raises(ConfigError, match="did you mean 'aero_pitch'"):
        load_config(p)


def test_warp_std_puts_the_strut_forces_warp_mode_into_R(tmp_path):
    """[estimator] warp_std_N: R = diag(meas_var) + v v^T with v = warp_std_N (1,-1,-1,1)/2, on by
    default in sqrt mode (1000 N), off in seed mode and at 0; a negative or non-number is an error."""
    from rt.estimation import WARP

    p = tmp_path / "c.toml"
    p.write_text("")
    assert load_config(p).estimator.meas_mode == tuple(1000.0 * w for w in WARP)
    p.write_text("[estimator]\nwarp_std_N = 400\n")
    assert load_config(p).estimator.meas_mode == (200.0, -200.0, -200.0, 200.0)
    p.write_text("[estimator]\nwarp_std_N = 0\n")
    assert not any(load_config(p).estimator.meas_mode)
    p.write_text("[estimator]\nmode = 'seed'\n")
    assert load_config(p).estimator.meas_mode == ()
    p.write_text("[estimator]\nwarp_std_N = 400\nmeas_mode = [1.0, 0.0, 0.0, 0.0]\n")
    with pytest.raises(ConfigError, match="warp_std_N and meas_mode both set"):
        load_config(p)
    for bad in ("-1", "'big'", "true", "nan"):
        p.write_text(f"[estimator]\nwarp_std_N = {bad}\n")
        with pytest.raises(ConfigError, match="estimator.warp_std_N = .*: must be a number >= 0"):
            load_config(p)


def test_the_drag_description_gives_the_estimators_speed_term_and_it_holds(tmp_path):
    """[vehicle] aero_cda_m2 and aero_pitch_arm_m: k_aero = rho/2 Cd A arm / L (rho 1.2), 0 when not
    described; the pipeline's estimator starts from it and holds it over a drive (given, not
    estimated: never excited), in both backends; out of range, or not a number, is an error."""
    import dataclasses

    import numpy as np

    from rt import kernel
    from rt.config import AIR_DENSITY_KGPM3, ControllerConfig
    from rt.pipeline import Pipeline

    p = tmp_path / "c.toml"
    p.write_text("[vehicle]\nwheelbase_m = 2.8\naero_cda_m2 = 2.0\naero_pitch_arm_m = 0.42\n")
    cfg = load_config(p)
    k = cfg.vehicle.aero_pitch_k()
    assert AIR_DENSITY_KGPM3 == 1.2 and k == pytest.approx(0.5 * 1.2 * 2.0 * 0.42 / 2.8)
    assert ControllerConfig().vehicle.aero_pitch_k() == 0.0
    rng = np.random.default_rng(4)
    for backend in ("numpy",) + (() if kernel.UNAVAILABLE else ("compiled",)):     # compiled: when built
        pipe = Pipeline(dataclasses.replace(cfg, estimator=cfg.estimator.replace(dt_s=0.001)), backend=backend)
        assert pipe.result.estimate.mean[16] == pytest.approx(k)
        for _ in range(300):
            u = np.r_[9.81 + rng.normal(0, 0.5, 4), rng.normal(0, 1.0, 2)]
            z = 4500.0 + rng.normal(0, 300.0, 4)
            r = pipe.step(u, z, None, None, 0.001, True, None, 20.0 + rng.normal(0, 2.0))
        assert r.estimate.mean[16] == pytest.approx(k, abs=1e-9) and not r.estimate.excited[16], backend
    for key, bad in (("aero_cda_m2", "-1.0"), ("aero_cda_m2", "'big'"), ("aero_pitch_arm_m", "9.0")):
        p.write_text(f"[vehicle]\n{key} = {bad}\n")
        with pytest.raises(ConfigError, match=f"vehicle.{key} = .*: must be a number in"):
            load_config(p)
    p.write_text("[vehicle]\naero_cd_m2 = 1.0\n")
    with pytest.raises(ConfigError, match="did you mean 'aero_cda_m2'"):
        load_config(p)


def test_the_struts_friction_asymmetry_is_a_vehicle_key_with_a_range(tmp_path):
    """[vehicle] strut_friction_asym: read, 0 when not given, in [0, 3]; a typo names the key."""
    p = tmp_path / "c.toml"
    p.write_text("[vehicle]\nstrut_friction_asym = 0.3\n")
    assert load_config(p).vehicle.strut_friction_asym == 0.3
    assert load_config(None).vehicle.strut_friction_asym == 0.0
    for bad in ("-0.1", "5.0", "'big'"):
        p.write_text(f"[vehicle]\nstrut_friction_asym = {bad}\n")
        with pytest.raises(ConfigError, match="vehicle.strut_friction_asym = .*: must be a number in"):
            load_config(p)
    p.write_text("[vehicle]\nstrut_friction_asymm = 0.3\n")
    with pytest.raises(ConfigError, match="did you mean 'strut_friction_asym'"):
        load_config(p)


def test_the_cg_height_is_a_vehicle_key_stated_when_defaulted_and_refused_in_stability(tmp_path):
    """[vehicle] cg_height_m: read and handed to the monitor; not given, the default and a flag
    saying so; out of [0.2, 3] m an error; the old [stability] key names where it went."""
    from rt.pipeline import Pipeline
    from rt.stability.warnings import DEFAULT_CG_HEIGHT_M

    p = tmp_path / "c.toml"
    p.write_text("[vehicle]\ncg_height_m = 0.55\n")
    veh = load_config(p).vehicle
    assert (veh.cg_height, veh.cg_height_defaulted) == (0.55, False)
    assert Pipeline(load_config(p), backend="numpy").monitor.h == 0.55
    d = load_config(None).vehicle
    assert (d.cg_height, d.cg_height_defaulted) == (DEFAULT_CG_HEIGHT_M, True)
    for bad in ("0.1", "4.0", "'high'"):
        p.write_text(f"[vehicle]\ncg_height_m = {bad}\n")
        with pytest.raises(ConfigError, match="vehicle.cg_height_m = .*: must be a number in"):
            load_config(p)
    p.write_text("[stability]\ncg_height_m = 0.84\n")
    with pytest.raises(ConfigError, match=r"stability.cg_height_m has moved to \[vehicle\] cg_height_m"):
        load_config(p)


@pytest.mark.parametrize("text,expected", [
    ("[stability]\nhold_s = 9\n", ": stability.hold_s = 9.0: must be in [0, 5]"),
    ("[stability]\ncritical_ttl_s = 0.8\n", ": stability: need 0 < critical_ttl_s < warning_ttl_s"),
    ("[estimator]\nconv_window_s = -1\n", ": estimator: conv_window_s = -1"),
])
def test_a_rejected_value_names_its_file_and_section_once(tmp_path, text, expected):
    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert msg.startswith(str(p) + expected), msg
    section = expected.split(":")[1].strip().split(".")[0]
    assert msg[len(str(p)):].count(section) == 1, msg            # not "stability: stability.hold_s"
