"""The issue-17 study's extended model (tools/experiments/model_terms.py): its in-place evaluator
is its reference prediction, and each term does what its docstring says."""
import numpy as np
import pytest

from rt.estimation import Hfltm
from rt.tools.experiments.model_terms import HfltmTerms, config


def test_bind_equals_predict_and_terms_act_as_documented():
    rng = np.random.default_rng(3)
    m = HfltmTerms(2.79, 1.49, 3)
    assert m.params[9:] == ("f_fl", "f_fr", "f_rl", "f_rr", "q_roll_f", "q_roll_r", "q_pitch")
    P = np.column_stack([rng.uniform(300, 500, (5, 4)), rng.uniform(0, 1, (5, 5)), rng.uniform(50, 150, (5, 4)),
                         rng.uniform(-300, 0, (5, 3))])
    u = np.r_[9.81 + rng.normal(0, 1, 4), 1.0, -2.0, np.tanh(rng.normal(0, 1, 4))]
    out = np.empty((5, 4))
    Pb, ub = P.copy(), u.copy()
    m.bind(Pb, ub, out)()
    np.testing.assert_allclose(out, m.predict(P, u), rtol=1e-12)
    base = Hfltm(wheelbase_m=2.79, track_m=1.49).predict(P[:, :9], u[:6])
    az = u[:4]
    want = base - P[:, 9:13] * u[6:10]
    want[:, 0] += P[:, 13] * (az[0] - az[1]) / 2 + P[:, 15] * (az[0] - az[2]) / 2      # front-left corner
    np.testing.assert_allclose(m.predict(P, u)[:, 0], want[:, 0], rtol=1e-12)
    assert len(config(3, 0.001).prior_mean) == 16 and len(config(0, 0.001).prior_mean) == 9
    # --warp-std: the product's warp mode in R, kept when the study adds its terms
    from rt.estimation import WARP
    assert config(3, 0.001, warp_std_N=1000.0).meas_mode == tuple(1000.0 * w for w in WARP)
    assert config(0, 0.001, warp_std_N=600.0).meas_mode == tuple(600.0 * w for w in WARP)
    assert config(3, 0.001).meas_mode == ()


def test_fixed_inertia_terms_are_held_and_the_friction_truth_is_read_per_corner():
    """--fixed-q holds the three inertia terms at the given values (the prior, no random walk);
    the friction truth is each corner's mean |friction| while its strut moves."""
    import types

    from rt.tools.experiments.model_terms import friction_truth

    cfg = config(2, 0.001, fixed_q=(185.0, 185.0, -52.0))
    assert cfg.prior_mean[9:] == (185.0, 185.0, -52.0)
    assert max(cfg.prior_std[9:]) <= 1e-3 and cfg.rw_rate[9:] == (0.0,) * 3
    assert config(2, 0.001).prior_mean[9:] == (0.0,) * 3 and config(2, 0.001).rw_rate[9:] == (1.0,) * 3
    t = np.linspace(0, 1, 1000)
    cols = {f"true_strut_friction_{c}_N": f * np.tanh(np.sin(20 * t) / 0.01) for c, f in
            zip(("fl", "fr", "rl", "rr"), (100.0, 120.0, 140.0, 160.0))}
    got = friction_truth(types.SimpleNamespace(columns=cols))
    assert got == pytest.approx({"f_fl": 100.0, "f_fr": 120.0, "f_rl": 140.0, "f_rr": 160.0}, rel=0.03)
    assert friction_truth(types.SimpleNamespace(columns={})) == {}


def test_the_dynamic_index_studys_body_is_the_one_four_masses_at_the_struts_describe():
    """tools/experiments/dynamic_index.py: its index-1 body has the inertias of four point masses at
    the struts that carry the body's mass at its CG (what HFLTM's corner masses assume), its other
    variants only the friction changed, and each model row the number of parameters it names."""
    from rt.config import MODEL_TERMS
    from rt.estimation import hfltm_config
    from rt.tools.experiments.dynamic_index import MODELS, index_one, variants
    from rt.tools.sim.vehicle import load_vehicle

    v = load_vehicle()
    m, s, y_cg = v.sprung_mass_kg, v.suspension.spring_track_m, v.track_m / 2 - v.l_m
    left = (s / 2 + y_cg) / s                           # the left struts' share: the masses' CG at y_cg
    ys = np.array([s / 2, -s / 2, s / 2, -s / 2]) - y_cg
    xs = np.array([v.a_m, v.a_m, -v.b_m, -v.b_m])
    mc = m * np.array([v.b_m * left, v.b_m * (1 - left), v.a_m * left, v.a_m * (1 - left)]) / v.wheelbase_m
    assert mc @ ys == pytest.approx(0.0, abs=1e-9) and mc @ xs == pytest.approx(0.0, abs=1e-9)
    one = index_one(v)
    assert one.roll_inertia_kgm2 == pytest.approx(mc @ ys ** 2, rel=1e-12)
    assert one.pitch_inertia_kgm2 == pytest.approx(mc @ xs ** 2, rel=1e-12)
    vs = list(variants(v).values())
    assert [x.suspension.friction_N for x in vs] == [v.suspension.friction_N, 0.0] * 2
    assert vs[0] == v and vs[2] == one
    sizes = [len(hfltm_config("sqrt", **dict(MODEL_TERMS["sqrt"], **t)).prior_mean) for t in MODELS.values()]
    assert sizes == [9, 12, 16, 17]
