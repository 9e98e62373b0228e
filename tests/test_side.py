"""StepRecord (one array the step kernel writes; fields are views of it) and the
divergence check the lockstep and the real-time sides share."""
import math

import numpy as np
import pytest

from common.control.side import RECORD_SIZE, ROW_LAYOUT, SideCore, StepRecord
from common.scenario import load_scenario
from master.operator import scripted_force

FIELDS = dict(chi=[1.0, 2.0, 0.3], chi_dot=[0.1, 0.2, 0.3], y=[1.001, 2.0, 0.3], x_hat=[1, 2, 0.3, 0, 0, 0],
              x_d=[1.5, 2, 0.3, 0.1, 0, 0], theta_hat=[0.5, -1, 0], theta_true=[0.4, -1, 0.1],
              s=[0.01, 0, 0], u=[1.0, -2.0, 0.5], tau=[3, 2, 1], force_ext=[5, 3, 0])


def test_fields_values_and_row_agree():
    rec = StepRecord.from_fields(**FIELDS)
    assert rec.data.shape == (RECORD_SIZE,)
    for name, v in FIELDS.items():
        np.testing.assert_array_equal(getattr(rec, name), v, err_msg=name)
    assert [list(v) for v in rec.values] == [list(map(float, v)) for v in FIELDS.values()]
    assert rec.x_hat_tuple == (1.0, 2.0, 0.3, 0.0, 0.0, 0.0)
    row = rec.row()
    trace_names = {"chi_hat": ("x_hat", 0), "chi_dot_hat": ("x_hat", 3)}
    for name, c, w in ROW_LAYOUT:
        field, off = trace_names.get(name, (name, 0))
        np.testing.assert_array_equal(row[c:c + w], FIELDS[field][off:off + w], err_msg=name)


@pytest.mark.parametrize("u, chi, bound, ok", [
    ([1.0, -2.0, 0.5], [1, 2, 0], 2.0, True),
    ([1.0, -2.0, 0.5], [1, 2, 0], 1.99, False),
    ([1.0, math.nan, 0.5], [1, 2, 0], 1e9, False),
    ([1.0, 0.0, 0.5], [1, math.inf, 0], 1e9, False),
])
def test_within(u, chi, bound, ok):
    rec = StepRecord.from_fields(**dict(FIELDS, u=u, chi=chi))
    assert rec.within(bound) is ok


def test_kernel_record_matches_its_fields():
    """A real step: the divergence input the kernel writes is max |u|, x_hat is the
    observer's estimate before its update, and the record does not alias the next one."""
    sc = load_scenario("paper")
    core = SideCore(sc, "master", np.random.default_rng(0))
    x0 = core.own_state_estimate_tuple()
    f_h = scripted_force(sc.operator, 1.0)
    recs = [core.step(x0, x0, f_h, False)]  # the first step starts the observer at Y(0) (14)
    for _ in range(50):
        before = core.observer.estimate()[0]
        recs.append(core.step(x0, x0, f_h, False))
        assert recs[-1].x_hat_tuple == before
    u = recs[-1].u
    assert np.abs(u).max() > 0
    assert recs[-1].within(float(np.abs(u).max())) and not recs[-1].within(float(np.abs(u).max()) * 0.999)
    np.testing.assert_array_equal(recs[-1].force_ext, f_h)
    assert not np.shares_memory(recs[-1].data, recs[-2].data)
    assert not np.array_equal(recs[-1].chi_dot, recs[-2].chi_dot)


def test_reset_starts_the_side_over():
    """reset() clears what the step kernel holds (observer, controller, safe hold, arm):
    the same inputs give the same records again (no noise, so no random stream to replay)."""
    sc = load_scenario("paper", ["sim.noise_std_m=0"])
    core = SideCore(sc, "slave", np.random.default_rng(0))
    x0 = core.own_state_estimate_tuple()
    x1 = tuple(v + 0.05 for v in x0[:3]) + (0.0, 0.0, 0.0)

    def run():
        return np.array([core.step(x1, x1, np.zeros(3), 100 <= j < 150).data for j in range(300)])

    first = run()
    core.reset()
    np.testing.assert_array_equal(run(), first)


def test_trace_buffer_returns_each_steps_fields_across_chunks():
    """The trace stores a step's record as one row and splits it into fields on read: each
    field is the record's, over a chunk boundary, and the force channel's next to it."""
    from common.runtime.trace import TRACE_FIELDS, TraceBuffer

    class Channel:
        def __init__(self, k):
            self.sent_force = (k, -k, 0.5 * k)
            self.record = ((2.0 * k, 0.0, 1.0), 3.0 * k)

    rng = np.random.default_rng(7)
    buf = TraceBuffer()
    n = TraceBuffer.CHUNK + 10
    recs = [StepRecord(rng.normal(size=RECORD_SIZE)) for _ in range(n)]
    for k, rec in enumerate(recs):
        buf.append(rec, k, 1000 * k, k % 3 == 0, Channel(float(k)), 7 * k)
    tr = buf.arrays()
    assert set(TRACE_FIELDS) | {"safe", "sample_ns", "j", "sim_ns"} == set(tr)
    for k in (0, 1, TraceBuffer.CHUNK - 1, TraceBuffer.CHUNK, n - 1):
        r = recs[k]
        np.testing.assert_array_equal(tr["chi"][k], r.chi)
        np.testing.assert_array_equal(tr["chi_dot"][k], r.chi_dot)
        np.testing.assert_array_equal(tr["chi_hat"][k], r.x_hat[:3])
        np.testing.assert_array_equal(tr["chi_dot_hat"][k], r.x_hat[3:])
        for f in ("theta_hat", "theta_true", "s", "u", "tau", "force_ext", "x_d"):
            np.testing.assert_array_equal(tr[f][k], getattr(r, f))
        np.testing.assert_array_equal(tr["force_sent"][k], (k, -k, 0.5 * k))
        np.testing.assert_array_equal(tr["force_rendered"][k], (2.0 * k, 0.0, 1.0))
        assert tr["energy_j"][k, 0] == 3.0 * k and tr["sim_ns"][k] == 7 * k and tr["j"][k] == k
        assert tr["sample_ns"][k] == 1000 * k and tr["safe"][k] == (k % 3 == 0)
    assert all(len(v) == n for v in tr.values())
