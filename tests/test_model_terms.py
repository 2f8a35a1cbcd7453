"""The issue-17 study's extended model (tools/experiments/model_terms.py): its in-place evaluator
is its reference prediction, and each term does what its docstring says."""
import numpy as np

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
