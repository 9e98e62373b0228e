"""The compiled step kernels (common.jit) give the same numbers as the same code run
as plain Python, bit for bit, through every branch a side step has: DSMC and PD,
tanh and sign, the filters, the safe state, a measured and a lumped operator force,
a wall."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from common.scenario import load_scenario
from common.tools.sim import simulate

ROOT = Path(__file__).resolve().parent.parent
REFERENCE = str(ROOT / "tests" / "data" / "reference_scenario.toml")

CASES = {
    # 60 % loss on m2s with a 5 ms watchdog: the slave enters and leaves its safe state
    "dsmc_safe_state": ["sim.duration_s=0.6", "network.m2s.loss_pct=60", "link.watchdog_timeout_ms=5",
                        "link.playout_delay_ms=0", "network.m2s.delay_ms=2", "network.s2m.delay_ms=2"],
    "pd": ["sim.duration_s=0.4", "controller.kind=pd"],
    "sign_filters_lumped_wall": ["sim.duration_s=0.4", "controller.master.reaching=sign",
                                 "controller.slave.velocity_cutoff_hz=20", "operator.force_input=lumped",
                                 "environment.kind=wall", "environment.wall_x_m=2.0", "sim.noise_std_m=0"],
}


def _traces() -> dict:
    out = {}
    for name, sets in CASES.items():
        for k, v in simulate(load_scenario(REFERENCE, sets)).trace.items():
            out[f"{name}/{k}"] = v
    return out


def _dump(path: str) -> None:
    np.savez(path, **_traces())


def test_compiled_kernels_match_plain_python(tmp_path):
    from common import jit
    from common.control.side import side_actuate, side_model

    assert jit.JIT_ENABLED
    plain = tmp_path / "plain.npz"
    env = dict(os.environ, BILATERAL_NO_JIT="1")
    subprocess.run([sys.executable, "-c", "import sys; from tests.test_jit import _dump; _dump(sys.argv[1])",
                    str(plain)], cwd=ROOT, env=env, check=True, timeout=300)
    compiled = _traces()
    assert side_model.signatures and side_actuate.signatures, "the side kernels did not compile"
    ref = np.load(plain)
    assert sorted(ref.files) == sorted(compiled)
    # the cases reach what they are there for
    assert compiled["dsmc_safe_state/safe_s"].any() and not compiled["dsmc_safe_state/safe_s"].all()
    assert np.any(compiled["sign_filters_lumped_wall/force_ext_s"][:, 0] < 0)  # in the wall
    for key in ref.files:
        np.testing.assert_array_equal(compiled[key], ref[key], err_msg=key)


def test_plain_python_mode_is_really_plain(tmp_path):
    """BILATERAL_NO_JIT=1 leaves the kernels as Python functions (for a debugger or profiler)."""
    code = ("import common.jit as j, common.control.side as s, inspect; "
            "print(j.JIT_ENABLED, inspect.isfunction(s.side_model))")
    env = dict(os.environ, BILATERAL_NO_JIT="1")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, check=True, capture_output=True,
                         text=True, timeout=60).stdout.split()
    assert out == ["False", "True"]


def test_compile_kernels_compiles_once_per_process():
    """The shells call it before their loops: afterwards the step kernel is compiled for the
    types a step gives it, and a second call (another scenario) costs nothing."""
    code = ("from common.scenario import load_scenario; from common.control.side import compile_kernels, side_model; "
            "first = compile_kernels(load_scenario('paper')); n = len(side_model.signatures); "
            "again = compile_kernels(load_scenario('paper', ['controller.kind=pd'])); "
            "print(first > 0, n, again, len(side_model.signatures))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, capture_output=True, text=True,
                         timeout=120).stdout.split()
    assert out == ["True", "1", "0.0", "1"]


def test_no_kernel_compiles_after_compile_kernels_not_even_in_a_catch_up():
    """On a new machine the first late step of a demo's slave compiled the catch-up's kernels
    (the observer's prediction, the held torque) in the loop: that step was 1.3 s late and the
    catch-up over 1.3 s of held torque diverged. The link's reference limiter compiled on the
    first packet received: a fresh clone's first CI test had its master stalled 1.5 s. After
    ``compile_kernels`` no step, stalled or not, master or slave, with packets flowing, compiles
    a kernel (a fresh process: no signature known before)."""
    code = """
import common.jit as j
from common.scenario import load_scenario
from common.parts import side_parts
from common.runtime.loop import FakeClock
from common.runtime.side_loop import SideLoop
from common.control.side import compile_kernels
sc = load_scenario('paper')
compile_kernels(sc)
# a master and a slave exchanging packets (the link's limiter runs on what arrives); a
# SideLoop compiles what its loop needs when it is built (compile_limiter), before any step
clock = FakeClock()
nodes = {}
for side, peer in (('master', 'slave'), ('slave', 'master')):
    nodes[side] = SideLoop(sc, side_parts(side), clock=clock,
                           publish_state=lambda b, peer=peer: nodes[peer].inbox.append((clock.now_ns(), b)))
before = [len(d.signatures) for d in j.DISPATCHERS]
for k in range(300):
    if k == 100:
        clock.inject_stall(5 * sc.h_ns)   # 5 periods late: a catch-up
    for node in nodes.values():
        node.step()
for node in nodes.values():
    assert node.caught_up_steps > 0 and node.link.accepted > 100, (node.caught_up_steps, node.link.accepted)
after = [len(d.signatures) for d in j.DISPATCHERS]
print([d.__name__ for d, a, b in zip(j.DISPATCHERS, before, after) if a != b], sum(before))
"""
    # a kernel loaded from numba's disk cache counts as a signature as a compiled one does
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, capture_output=True,
                         text=True, timeout=300).stdout.strip()
    assert out.startswith("[] "), out        # no kernel compiled in the loop
    assert int(out.split()[-1]) > 0, out       # and compile_kernels compiled some
