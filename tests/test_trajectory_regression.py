"""Speed-ups must not change results: pinned scenarios (jitter, loss, 2 mm noise) against
trajectories recorded earlier. ``reference``: DSMC, tanh, ``latest`` link mode, the gains
before the fast path existed; ``default``: the default configuration (DSMC with the current
gains, ``playout`` link mode with auto D; x_d pins the link's reference too); ``pd``: the PD
baseline. Each scenario file is fully explicit, so changing a default does not move a pin."""
from pathlib import Path

import numpy as np
import pytest

from common.scenario import load_scenario
from common.tools.sim import simulate

DATA = Path(__file__).parent / "data"


@pytest.mark.parametrize("name", ["reference", "default", "pd"])
def test_trajectories_unchanged(name):
    ref = np.load(DATA / f"{name}_trace.npz")
    sc = load_scenario(str(DATA / f"{name}_scenario.toml"))
    assert (sc.controller.kind, sc.link.mode) == {"reference": ("dsmc", "latest"), "default": ("dsmc", "playout"),
                                                  "pd": ("pd", "playout")}[name]
    trace = simulate(sc).trace
    for key in ref.files:
        got = trace[key][::10]
        scale = max(1.0, float(np.max(np.abs(ref[key]))))
        np.testing.assert_allclose(got, ref[key], rtol=0, atol=1e-9 * scale, err_msg=key)
