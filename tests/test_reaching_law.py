"""Reaching law (82)-(83) in isolation, and Theorem 3's switching band (87)."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.control.config import DSMCConfig
from common.control.sliding_mode import ReachingLaw, switching_band

H = 1e-3
PAPER = DSMCConfig()
DEFAULT_SLAVE = DSMCConfig(p=11.25, reaching_gain=0.00375)


def test_index_term_83():
    rl = ReachingLaw(PAPER, H)
    assert rl.index(np.array([0.0]))[0] == pytest.approx(1.0)
    assert rl.index(np.array([5.0]))[0] == pytest.approx(PAPER.delta)
    # with the paper's values Phi < 0.99 only once |s| > 0.481 (an earlier reading said 0.52:
    # (1 - delta)(1 - exp(-phi s^gamma)) = 0.01 gives s = (-ln(1 - 0.01/0.75)/20)^(1/10))
    threshold = (-np.log(1 - 0.01 / 0.75) / 20) ** 0.1
    assert threshold == pytest.approx(0.481, abs=1e-3)
    assert rl.index(np.array([threshold - 1e-3]))[0] > 0.99 > rl.index(np.array([threshold + 1e-3]))[0]


@settings(max_examples=150, deadline=None)
@given(cfg=st.sampled_from([PAPER, DEFAULT_SLAVE]),
       frac=st.floats(0.0, 0.95),
       s0=st.floats(-3.0, 3.0),
       seed=st.integers(0, 2**32 - 1),
       kind=st.sampled_from(["random", "plus", "minus", "alternating"]))
def test_theorem3_band_holds_with_lemma5_width(cfg, frac, s0, seed, kind):
    """Under any per-step disturbance |varsigma(j)| <= varsigma <= lambda (86), s enters
    |s| <= 0.2785 sigma lambda / (lambda - varsigma Phi) and stays there."""
    rl = ReachingLaw(cfg, H)
    vs = frac * cfg.reaching_gain
    rng = np.random.default_rng(seed)
    band = float(switching_band(cfg, vs, phi=1.0))
    s = np.array([s0])
    for j in range(1500):
        d = {"random": rng.uniform(-vs, vs), "plus": vs, "minus": -vs,
             "alternating": vs * (-1) ** j}[kind]
        s = rl.step(s) + d
        if j > 1000:
            assert abs(s[0]) <= band * (1 + 1e-9)


def test_theorem3_band_as_printed_with_delta_fails():
    """Regression: (87) prints delta where Lemma 5's tanh width (sigma) belongs. With
    delta, a constant varsigma = lambda/2 settles at |s| = 0.150 > band = 0.139."""
    rl = ReachingLaw(PAPER, H)
    vs = 0.5 * PAPER.reaching_gain
    s = np.array([0.0])
    for _ in range(2000):
        s = rl.step(s) + vs
    printed_band = float(switching_band(PAPER, vs, phi=1.0, width=PAPER.delta))
    assert s[0] > printed_band
    assert s[0] <= float(switching_band(PAPER, vs, phi=1.0))


def test_sign_variant_chatters_at_lambda_scale():
    cfg = DSMCConfig(reaching="sign")
    rl = ReachingLaw(cfg, H)
    s = np.array([0.3])
    traj = []
    for _ in range(500):
        s = rl.step(s)
        traj.append(s[0])
    tail = np.abs(traj[-100:])
    # never settles: sign() keeps |s| near lambda / (1 + (1 - p h))
    assert tail.min() > 0.05 and tail.max() < 0.2
