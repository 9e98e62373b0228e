"""Speed-ups must not change results: a pinned scenario (jitter, loss, 2 mm noise)
against the trajectories recorded before the fast path existed."""
from pathlib import Path

import numpy as np

from common.scenario import load_scenario
from common.tools.sim import simulate

DATA = Path(__file__).parent / "data"


def test_trajectories_unchanged():
    ref = np.load(DATA / "reference_trace.npz")
    trace = simulate(load_scenario(str(DATA / "reference_scenario.toml"))).trace
    for key in ref.files:
        got = trace[key][::10]
        scale = max(1.0, float(np.max(np.abs(ref[key]))))
        np.testing.assert_allclose(got, ref[key], rtol=0, atol=1e-9 * scale, err_msg=key)
