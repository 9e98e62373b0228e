"""One side's control step, pure: measure -> observe -> control -> actuate.

``SideCore.step`` takes the reference the link delivered and the external task
force, steps the DART arm by one sampling period and returns what the side
publishes (its estimated state X^) and records (u, s, estimates, ground truth).
The same object runs in the lockstep simulator and in the real-time process.

The step's arithmetic is compiled kernels (``common.jit``) around DART's step:
``side_model`` (kinematics, nominal model, the reference; the law's context), the
controller kind's own kernel (``common.kinds.ControllerKind``, ``common.control.law``),
``side_actuate`` (actuator limits, the joint torque to apply, the observer) and
``side_truth`` (the ground-truth disturbance from DART's q'').
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from common.control.law import C_F, C_GRAVITY, C_J_INV, C_M, C_S, C_THETA_HAT, C_U, C_X_D, C_X_D_NEXT, C_X_HAT, CONTEXT_SIZE
from common.control.observer import AESO, aeso_update
from common.errors import ConfigError
from common.jit import kernel
from common.kinds import CONTROLLERS
from common.plant.arm import Arm, applied_torque, inv3_scalar, planar3_kinematics_scalar

if TYPE_CHECKING:
    from common.scenario import Scenario

_FIELDS = ("chi", "chi_dot", "y", "x_hat", "x_d", "theta_hat", "theta_true", "s", "u", "tau", "force_ext")

# (name, first column, width) of a record's data: the trace row (ROW_LAYOUT, 36 floats), then y
ROW_LAYOUT = (("chi", 0, 3), ("chi_dot", 3, 3), ("chi_hat", 6, 3), ("chi_dot_hat", 9, 3), ("theta_hat", 12, 3),
              ("theta_true", 15, 3), ("s", 18, 3), ("u", 21, 3), ("tau", 24, 3), ("force_ext", 27, 3),
              ("x_d", 30, 6))
ROW_WIDTH = 36
R_CHI, R_CHI_DOT, R_X_HAT, R_THETA_HAT, R_THETA_TRUE, R_S, R_U, R_TAU, R_FORCE_EXT, R_X_D, R_Y = (
    0, 3, 6, 12, 15, 18, 21, 24, 27, 30, 36)
R_U_ABS_MAX = 39  # max |u_k| the law asked for before the actuator limits, NaN when u or chi is
# not finite (the divergence check's input)
RECORD_SIZE = 40
_SLICES = {"chi": (R_CHI, 3), "chi_dot": (R_CHI_DOT, 3), "y": (R_Y, 3), "x_hat": (R_X_HAT, 6),
           "x_d": (R_X_D, 6), "theta_hat": (R_THETA_HAT, 3), "theta_true": (R_THETA_TRUE, 3), "s": (R_S, 3),
           "u": (R_U, 3), "tau": (R_TAU, 3), "force_ext": (R_FORCE_EXT, 3)}


def _field(name: str):
    start, width = _SLICES[name]

    def get(self):
        return self.data[start:start + width]

    return property(get, doc=f"{name} (a view of the record's data)")


class StepRecord:
    """Everything one step produced, for telemetry, traces and metrics: one array of
    ``RECORD_SIZE`` floats the step kernel wrote, each field a view of it.

    chi, chi_dot: true task state before the step; y: measured position; x_hat: the
    published estimate (chi^, chi_dot^) at j; x_d: the reference tracked at j;
    theta_hat; theta_true: ground-truth lumped disturbance at j; s; u: task force
    (N, N, N m) after its limit; tau: joint torque (N m) after its limit (``arm.max_*``);
    force_ext: F_h on the master, -F_e on the slave.

    Parameters
    ----------
    data : ndarray, shape (RECORD_SIZE,)
        The record, float64, indexed by the ``R_*`` constants (held, not copied).
    """

    __slots__ = ("data",)

    def __init__(self, data: np.ndarray):
        self.data = data

    @classmethod
    def from_fields(cls, chi, chi_dot, y, x_hat, x_d, theta_hat, theta_true, s, u, tau, force_ext) -> StepRecord:
        """A record built from its fields (tests, replays); ``within``'s max |u_k| is computed.

        Parameters
        ----------
        chi, chi_dot : array_like, shape (3,)
            True task position (m, m, rad) and velocity (m/s, m/s, rad/s) before the step.
        y : array_like, shape (3,)
            Measured position (m, m, rad).
        x_hat : array_like, shape (6,)
            The published estimate (chi^, chi_dot^) at j.
        x_d : array_like, shape (6,)
            The reference tracked at j.
        theta_hat, theta_true : array_like, shape (3,)
            Estimated and ground-truth lumped disturbance (m/s^2, m/s^2, rad/s^2).
        s : array_like, shape (3,)
            The law's reported sliding variable.
        u : array_like, shape (3,)
            Task force (N, N, N m).
        tau : array_like, shape (3,)
            Joint torque (N m).
        force_ext : array_like, shape (3,)
            External task force (N, N, N m).

        Returns
        -------
        StepRecord
            A record on a new array.
        """
        data = np.empty(RECORD_SIZE)
        for name, v in zip(_FIELDS, (chi, chi_dot, y, x_hat, x_d, theta_hat, theta_true, s, u, tau, force_ext)):
            start, width = _SLICES[name]
            data[start:start + width] = v
        u, c = data[R_U:R_U + 3], data[R_CHI:R_CHI + 3]
        data[R_U_ABS_MAX] = np.abs(u).max() if np.isfinite(u).all() and np.isfinite(c).all() else np.nan
        return cls(data)

    chi = _field("chi")
    chi_dot = _field("chi_dot")
    y = _field("y")
    x_hat = _field("x_hat")
    x_d = _field("x_d")
    theta_hat = _field("theta_hat")
    theta_true = _field("theta_true")
    s = _field("s")
    u = _field("u")
    tau = _field("tau")
    force_ext = _field("force_ext")

    @property
    def values(self) -> tuple:
        """The fields in ``_FIELDS`` order as lists of floats."""
        d = self.data.tolist()
        return tuple(d[a:a + w] for a, w in (_SLICES[n] for n in _FIELDS))

    @property
    def x_hat_tuple(self) -> tuple:
        """x_hat as 6 floats (what the side publishes)."""
        return tuple(self.data[R_X_HAT:R_X_HAT + 6].tolist())

    def row(self) -> np.ndarray:
        """The trace row: 36 floats in ``ROW_LAYOUT`` order (a view).

        Returns
        -------
        ndarray, shape (ROW_WIDTH,)
            A view of the record's first ``ROW_WIDTH`` floats.
        """
        return self.data[:ROW_WIDTH]

    def within(self, bound: float) -> bool:
        """|u_k| <= bound for all k as the law asked for it, before the actuator limits (False for
        NaN), and chi finite: the divergence check.

        Parameters
        ----------
        bound : float
            The largest |u_k| allowed (N for x, y; N m for phi).

        Returns
        -------
        bool
            True when the step is within the bound.
        """
        return bool(self.data[R_U_ABS_MAX] <= bound)

    def __repr__(self) -> str:
        return "StepRecord(" + ", ".join(f"{f}={getattr(self, f)!r}" for f in _FIELDS) + ")"


# SideCore.params: link lengths (3), nominal mass factor, F known to the observer, safe-state
# damping (3), whether the law reads the task gravity, actuator limits: task force (3), joint torque (3);
# the reference's wrist radius: largest, smallest
P_L, P_K, P_FORCE_KNOWN, P_SAFE_DAMPING, P_GRAVITY, P_U_MAX, P_TAU_MAX, P_W_MAX, P_W_MIN = 0, 3, 4, 5, 8, 9, 12, 15, 16
P_SIZE = 17
# SideCore.state: the safe state's held reference (6) and whether it is held; J (9), J' q' (3)
# and v (3) of the step, for the ground truth after DART's step; M^-1 (9) and f (3) of the step
S_HOLD, S_HOLDING, S_J, S_JD, S_V, S_MI, S_F = 0, 6, 7, 16, 19, 22, 31
S_SIZE = 34


class SideCore:
    """One arm with its observer and controller, stepped at h.

    Parameters
    ----------
    scenario : Scenario
        The run's settings: the arm, observer, controller, operator and architecture sections
        and h (``sim.h_s``, s).
    side : {"master", "slave"}
        Which arm this is.
    rng : numpy.random.Generator
        The source of the measurement noise (``sim.noise_std_m``).

    Raises
    ------
    ValueError
        When ``side`` is neither ``"master"`` nor ``"slave"``.
    ConfigError
        When the observer or the controller was built for another h, or the observer's
        error dynamics are unstable (``AESO``).
    """

    def __init__(self, scenario: Scenario, side: str, rng: np.random.Generator):
        if side not in ("master", "slave"):
            raise ValueError(f"side must be 'master' or 'slave', got {side!r}")
        h_s = scenario.h_s
        self.side = side
        self.h_s = h_s
        self.arm = Arm(scenario.arm, h_s, side)
        self.observer = AESO(scenario.observer, h_s)
        ctrl = scenario.controller
        self.kind = CONTROLLERS.get(ctrl.kind)
        self.controller = self.kind.build(ctrl, side, h_s)
        for part in (self.observer, self.controller):
            if part.h_s != h_s:
                raise ConfigError("sim.h_s", f"{type(part).__name__} has h = {part.h_s}, side has {h_s}")
        self.safe_damping = tuple(float(x) for x in ctrl.safe_damping)
        self.noise_std_m = scenario.sim.noise_std_m
        self.rng = rng
        self.force_known = scenario.operator.force_input == "measured"
        if side == "slave" and scenario.architecture.slave_force_input == "lumped":
            # F_e in the slave's Theta: its disturbance compensation holds the master's
            # position against the wall (a stiff servo at low frequency; common.control.architecture)
            self.force_known = False
        # one row of zeros without noise; with noise, blocks drawn as they are used
        self._noise_buf = np.zeros((0 if self.noise_std_m > 0 else 1, 3))
        self._noise_i = 0
        self._gravity = self.kind.needs_gravity
        self._law = self.controller.kernel
        self._ctx = np.zeros(CONTEXT_SIZE)
        P = np.zeros(P_SIZE)
        P[P_L:P_L + 3] = self.arm.link_lengths
        P[P_K] = self.arm.nominal_k
        P[P_FORCE_KNOWN] = self.force_known
        P[P_SAFE_DAMPING:P_SAFE_DAMPING + 3] = self.safe_damping
        P[P_GRAVITY] = self._gravity
        P[P_U_MAX:P_U_MAX + 3] = scenario.arm.max_task_force_n
        P[P_TAU_MAX:P_TAU_MAX + 3] = scenario.arm.max_joint_torque_nm
        l1, l2, _ = scenario.arm.link_lengths_m
        f = scenario.arm.workspace_fraction
        P[P_W_MAX] = f * (l1 + l2)
        P[P_W_MIN] = abs(l1 - l2) + (1.0 - f) * (l1 + l2)
        self.params = P
        self.state = np.zeros(S_SIZE)
        self._torque = np.zeros(3)
        self._zeros3 = np.zeros(3)
        # the kernels' arguments that are the same arrays every step (states change in place)
        self._model_held = (P, self.state, self.observer._z)
        self._actuate_held = (self.arm.disturbance_params, self.arm.has_disturbance, P, self.state,
                              self.observer._z, self.observer._gain_rows, self.observer._consts, self._torque)
        self.j = 0

    def reset(self) -> None:
        self.state[:] = 0.0
        self.arm.reset()
        self.observer.reset()
        self.controller.reset()
        self.j = 0

    def own_state_estimate(self) -> np.ndarray:
        """X^(j) = (chi^, chi_dot^): what this side publishes at j.

        Returns
        -------
        ndarray, shape (6,)
            (chi^, chi_dot^) (m, m, rad; m/s, m/s, rad/s); before the first step, the arm's
            true pose with zero velocity.
        """
        return np.array(self.own_state_estimate_tuple())

    def own_state_estimate_tuple(self) -> tuple:
        """``own_state_estimate`` as 6 floats.

        Returns
        -------
        tuple of 6 float
            (chi^, chi_dot^) (m, m, rad; m/s, m/s, rad/s).
        """
        if not self.observer._started:
            return self.arm.kinematics()[2] + (0.0, 0.0, 0.0)
        return self.observer.estimate()[0]

    def _noise_row(self) -> int:
        """Index of the next measurement noise sample (3 floats) in ``_noise_buf``. Drawn
        from ``rng`` in blocks: a block of (n, 3) normals is the same stream as n draws of 3
        (numpy Generator). Without noise, one row of zeros."""
        if self.noise_std_m <= 0:
            return 0
        i = self._noise_i
        if i >= len(self._noise_buf):
            self._noise_buf = self.rng.normal(0.0, self.noise_std_m, (self.NOISE_BLOCK, 3))
            i = 0
        self._noise_i = i + 1
        return i

    NOISE_BLOCK = 1000

    def step(self, x_d, x_d_next, force_ext, safe: bool = False) -> StepRecord:
        """One step (see the module docstring). x_d, x_d_next: 6 values; force_ext: 3
        values (arrays or sequences).

        Parameters
        ----------
        x_d, x_d_next : array_like, shape (6,)
            The reference the link delivered for j and j + 1 (m, m, rad; m/s, m/s, rad/s).
        force_ext : array_like, shape (3,)
            The external task force on the end effector this step (N, N, N m): F_h on the
            master, the environment's force source on the slave.
        safe : bool, optional
            The side is in its safe state (no fresh packet): the reference is held where the
            side entered it and ``controller.safe_damping`` is added.

        Returns
        -------
        StepRecord
            What the step produced (on a new array).
        """
        arm = self.arm
        obs = self.observer
        q, dq = arm.joint_state()
        i = self._noise_row()
        if not obs._started:
            obs.initialise(np.asarray(arm.kinematics()[2]) + self._noise_buf[i])
        if type(x_d) is not tuple:
            x_d = tuple(float(v) for v in x_d)
        if type(x_d_next) is not tuple:
            x_d_next = tuple(float(v) for v in x_d_next)
        if not isinstance(force_ext, np.ndarray) or force_ext.dtype != np.float64:
            force_ext = np.asarray(force_ext, dtype=float)
        sk = arm.skel
        rec = np.empty(RECORD_SIZE)
        ctx = self._ctx
        safe = bool(safe)
        side_model(q, dq, sk.getMassMatrix(), sk.getCoriolisForces(),
                   sk.getGravityForces() if self._gravity else self._zeros3, self._noise_buf, i,
                   x_d, x_d_next, safe, *self._model_held, rec, ctx)
        ctrl = self.controller
        self._law(ctrl.params, ctrl.state, ctx)
        side_actuate(force_ext, safe, arm.t_s, obs.j, rec, ctx, *self._actuate_held)
        side_truth(arm.advance(self._torque), self.state, rec)
        obs.j += 1
        self.j += 1
        return StepRecord(rec)

    def catch_up(self, n: int) -> int:
        """The plant keeps wall time: n periods went by with no control step (a real-time
        loop that started late). The arm integrates them with its torque held
        (``Arm.advance_held``) and the observer predicts over them with its input v held
        (``AESO.predict``), so the next step measures, estimates and controls at the true
        time. The controller's filters (reference, own velocity, Theta^) take one sample
        per control step and resume from their last one. Past the drives' watchdog
        (``ArmConfig.drive_timeout_ms``) the brakes held the arm: the observer predicts over
        the held part only and then takes the hand where the brakes left it, at rest once
        they stopped it (its lumped disturbance estimate kept). The lockstep never calls this.
        Returns the substeps done (0 before the first step).

        Parameters
        ----------
        n : int
            Sampling periods that went by with no control step.

        Returns
        -------
        int
            The substeps done (0 before the first step).
        """
        arm = self.arm
        done = arm.advance_held(n)
        if done:
            self.observer.predict(done - arm.braked_periods, self.state[S_V:S_V + 3])
            if arm.braked:   # the drives report their brakes: where the hand is, at rest once stopped
                kin = arm.kinematics()
                self.observer.brake(kin[2], kin[3])
        return done


_compiled_kinds: set[str] = set()


def compile_kernels(scenario: Scenario) -> float:
    """Compile the step kernels (or load them from numba's disk cache) by stepping a
    throwaway side once, and every registered controller kind's kernel; returns the seconds
    it took, 0 once done in this process (every scenario gives the kernels the same argument
    types; a kind registered later is compiled by the next call). The shells call it before
    their loops, so that no real step pays for a compile (seconds, the first time on a machine).
    A catch-up too: its kernels compile on the first late step otherwise, and a catch-up over
    that long a held torque can diverge. The link's reference limiter:
    ``common.wire.limiter.compile_limiter``.

    Parameters
    ----------
    scenario : Scenario
        Any valid scenario (its master side is built and stepped once).

    Returns
    -------
    float
        The seconds the compilation took (0.0 when nothing was left to compile).
    """
    import time

    missing = [k for k in CONTROLLERS.all() if k.name not in _compiled_kinds]
    if not missing:
        return 0.0
    t0 = time.perf_counter()
    if not _compiled_kinds:
        core = SideCore(scenario, "master", np.random.default_rng(0))
        x0 = core.own_state_estimate_tuple()
        core.step(x0, x0, np.zeros(3), False)
        core.catch_up(1)
    for kind in missing:
        law = kind.build(scenario.controller, "master", scenario.h_s)
        law.kernel(law.params.copy(), law.state.copy(), np.zeros(CONTEXT_SIZE))
        _compiled_kinds.add(kind.name)
    return time.perf_counter() - t0


@kernel
def side_model(q, dq, M_joint, Cdq_joint, g_joint, noise, noise_row, x_d, x_d_next, safe, P, S, z, rec, ctx):
    """Measure and model: everything of a step before the control law. Writes the law's
    context (``common.control.law``) into ``ctx``, the record's chi, chi_dot, y, x_hat, x_d
    and theta_hat into ``rec`` and the step's J, J' q', M^-1 and f into ``S``.

    Parameters
    ----------
    q, dq : ndarray, shape (3,)
        Joint positions (rad) and velocities (rad/s), the encoders'.
    M_joint : ndarray, shape (3, 3)
        The plant's joint mass matrix from DART (kg m^2); the nominal model takes k times it.
    Cdq_joint : ndarray, shape (3,)
        The plant's Coriolis and centrifugal joint forces C q' (N m).
    g_joint : ndarray, shape (3,)
        The plant's gravity joint forces (N m); zeros when the law does not read the task
        gravity.
    noise : ndarray, shape (n, 3)
        Measurement noise samples (m, m, rad).
    noise_row : int
        The row of ``noise`` this step adds to chi (9).
    x_d, x_d_next : tuple of 6 float
        The reference for j and j + 1 (m, m, rad; m/s, m/s, rad/s), moved into the workspace.
    safe : bool
        The side is in its safe state: the reference is held where it entered it.
    P : ndarray, shape (P_SIZE,)
        The side's parameters, float64, indexed by the ``P_*`` constants (``SideCore.params``).
    S : ndarray, shape (S_SIZE,)
        The side's state, float64, indexed by the ``S_*`` constants (``SideCore.state``);
        updated in place.
    z : ndarray, shape (9,)
        The observer's Z^ row-major (chi^, chi_dot^, Theta^), read.
    rec : ndarray, shape (RECORD_SIZE,)
        The step's record, indexed by the ``R_*`` constants (``StepRecord``), written.
    ctx : ndarray, shape (CONTEXT_SIZE,)
        The law's context (``common.control.law``), written.
    """
    q0, q1, q2 = q[0], q[1], q[2]
    dq0, dq1, dq2 = dq[0], dq[1], dq[2]
    chi, chi_dot, J, Jd = planar3_kinematics_scalar((P[P_L], P[P_L + 1], P[P_L + 2]), q0, q1, q2, dq0, dq1, dq2)
    rec[R_Y] = chi[0] + noise[noise_row, 0]  # (9)
    rec[R_Y + 1] = chi[1] + noise[noise_row, 1]
    rec[R_Y + 2] = chi[2] + noise[noise_row, 2]
    # nominal model (5)-(7) from the encoders: M_o = J^-T M J^-1, H = M_o^-1 = J M^-1 J^T,
    # f = J' q' - J M^-1 C q' (gravity and the rest are in Theta). The nominal arm is the
    # plant with every link's mass times k: M, C q' and g are k times the plant's.
    k = P[P_K]
    M = (k * M_joint[0, 0], k * M_joint[0, 1], k * M_joint[0, 2], k * M_joint[1, 0], k * M_joint[1, 1],
         k * M_joint[1, 2], k * M_joint[2, 0], k * M_joint[2, 1], k * M_joint[2, 2])
    c0, c1, c2 = k * Cdq_joint[0], k * Cdq_joint[1], k * Cdq_joint[2]
    Mi = inv3_scalar(M)
    Ji = inv3_scalar(J)
    j0, j1, j2, j3, j4, j5, j6, j7, j8 = J
    mc0 = Mi[0] * c0 + Mi[1] * c1 + Mi[2] * c2
    mc1 = Mi[3] * c0 + Mi[4] * c1 + Mi[5] * c2
    mc2 = Mi[6] * c0 + Mi[7] * c1 + Mi[8] * c2
    jd0 = Jd[0] * dq0 + Jd[1] * dq1 + Jd[2] * dq2
    jd1 = Jd[3] * dq0 + Jd[4] * dq1 + Jd[5] * dq2
    jd2 = Jd[6] * dq0 + Jd[7] * dq1 + Jd[8] * dq2
    f0 = jd0 - (j0 * mc0 + j1 * mc1 + j2 * mc2)
    f1 = jd1 - (j3 * mc0 + j4 * mc1 + j5 * mc2)
    f2 = jd2 - (j6 * mc0 + j7 * mc1 + j8 * mc2)
    # the reference within the workspace, away from the elbow's singularities
    x_d = _in_workspace(x_d, P[P_L + 2], P[P_W_MIN], P[P_W_MAX])
    x_d_next = _in_workspace(x_d_next, P[P_L + 2], P[P_W_MIN], P[P_W_MAX])
    if safe:
        # safe state: the reference freezes where the side was when it entered it
        if not S[S_HOLDING]:
            S[S_HOLD], S[S_HOLD + 1], S[S_HOLD + 2] = z[0], z[1], z[2]
            S[S_HOLD + 3], S[S_HOLD + 4], S[S_HOLD + 5] = 0.0, 0.0, 0.0
            S[S_HOLDING] = 1.0
        x_d = (S[S_HOLD], S[S_HOLD + 1], S[S_HOLD + 2], S[S_HOLD + 3], S[S_HOLD + 4], S[S_HOLD + 5])
        x_d_next = x_d
    else:
        S[S_HOLDING] = 0.0
    if P[P_GRAVITY]:
        g0, g1, g2 = k * g_joint[0], k * g_joint[1], k * g_joint[2]  # task-space gravity J^-T g
        ctx[C_GRAVITY] = Ji[0] * g0 + Ji[3] * g1 + Ji[6] * g2
        ctx[C_GRAVITY + 1] = Ji[1] * g0 + Ji[4] * g1 + Ji[7] * g2
        ctx[C_GRAVITY + 2] = Ji[2] * g0 + Ji[5] * g1 + Ji[8] * g2
    for n in range(6):
        ctx[C_X_HAT + n] = z[n]
        ctx[C_X_D + n] = x_d[n]
        ctx[C_X_D_NEXT + n] = x_d_next[n]
        rec[R_X_HAT + n] = z[n]
        rec[R_X_D + n] = x_d[n]
    for n in range(9):
        ctx[C_J_INV + n] = Ji[n]
        ctx[C_M + n] = M[n]
        S[S_J + n] = J[n]
        S[S_MI + n] = Mi[n]
    ctx[C_F], ctx[C_F + 1], ctx[C_F + 2] = f0, f1, f2
    S[S_F], S[S_F + 1], S[S_F + 2] = f0, f1, f2
    S[S_JD], S[S_JD + 1], S[S_JD + 2] = jd0, jd1, jd2
    for n in range(3):
        ctx[C_THETA_HAT + n] = z[6 + n]
        rec[R_THETA_HAT + n] = z[6 + n]
        rec[R_CHI + n] = chi[n]
        rec[R_CHI_DOT + n] = chi_dot[n]


@kernel
def side_actuate(F, safe, t_s, obs_j, rec, ctx, disturbance_params, has_disturbance, P, S, z, gain_rows,
                 obs_consts, torque):
    """Act and observe: everything of a step after the control law and before DART's. From the
    law's u in ``ctx``: the safe state's damping, the actuator limits, the joint torque to apply
    (into ``torque``), the observer's update of Z^ (in place) and the record's s, u, tau, force_ext.

    Parameters
    ----------
    F : ndarray, shape (3,)
        The external task force on the end effector (N, N, N m), float64: F_h on the master,
        the environment's force source on the slave.
    safe : bool
        The side is in its safe state: ``P[P_SAFE_DAMPING:]`` damps chi_dot^.
    t_s : float
        The arm's time (s), for the joint disturbance B_q(t).
    obs_j : int
        The observer's step index into its gain schedule.
    rec : ndarray, shape (RECORD_SIZE,)
        The step's record (``side_model`` wrote its first part); s, u, tau, force_ext and
        max |u_k| written.
    ctx : ndarray, shape (CONTEXT_SIZE,)
        The law's context (``common.control.law``) after the law: x_hat, u and s read.
    disturbance_params : ndarray, shape (9,)
        The joint disturbance's (amplitude N m, frequency rad/s, phase rad) per joint
        (``Arm.disturbance_params``).
    has_disturbance : bool
        Whether any amplitude is non-zero.
    P : ndarray, shape (P_SIZE,)
        The side's parameters, float64, indexed by the ``P_*`` constants (``SideCore.params``).
    S : ndarray, shape (S_SIZE,)
        The side's state, float64, indexed by the ``S_*`` constants: J, M^-1 and f read, the
        observer's input v written.
    z : ndarray, shape (9,)
        The observer's Z^ row-major (chi^, chi_dot^, Theta^), updated in place (13).
    gain_rows : ndarray, shape (N, 3)
        The observer's gain schedule L_j (``AESO._gain_rows``).
    obs_consts : ndarray, shape (4,)
        (A~_01, A~_02, B~_0, B~_1) of (13) (``AESO._consts``).
    torque : ndarray, shape (3,)
        Output: the joint torque to hold over the step (N m), tau - B_q(t) + J^T F.
    """
    x3, x4, x5 = ctx[C_X_HAT + 3], ctx[C_X_HAT + 4], ctx[C_X_HAT + 5]
    u0, u1, u2 = ctx[C_U], ctx[C_U + 1], ctx[C_U + 2]
    if safe:
        b = P_SAFE_DAMPING
        u0, u1, u2 = u0 - P[b] * x3, u1 - P[b + 1] * x4, u2 - P[b + 2] * x5
    # what the law asked for, before the actuator limits: the divergence check's input
    finite = (u0 * 0.0 + u1 * 0.0 + u2 * 0.0 + rec[R_CHI] * 0.0 + rec[R_CHI + 1] * 0.0
              + rec[R_CHI + 2] * 0.0 == 0.0)
    u_demand = max(abs(u0), abs(u1), abs(u2)) if finite else np.nan
    # actuator limits: the task force, then the joint torque tau = J^T u
    u0, u1, u2 = _clamp(u0, P[P_U_MAX]), _clamp(u1, P[P_U_MAX + 1]), _clamp(u2, P[P_U_MAX + 2])
    J = (S[S_J], S[S_J + 1], S[S_J + 2], S[S_J + 3], S[S_J + 4], S[S_J + 5], S[S_J + 6], S[S_J + 7], S[S_J + 8])
    j0, j1, j2, j3, j4, j5, j6, j7, j8 = J
    tau0, tau1, tau2 = j0 * u0 + j3 * u1 + j6 * u2, j1 * u0 + j4 * u1 + j7 * u2, j2 * u0 + j5 * u1 + j8 * u2
    ts0, ts1, ts2 = _clamp(tau0, P[P_TAU_MAX]), _clamp(tau1, P[P_TAU_MAX + 1]), _clamp(tau2, P[P_TAU_MAX + 2])
    tau_saturated = ts0 != tau0 or ts1 != tau1 or ts2 != tau2
    tau0, tau1, tau2 = ts0, ts1, ts2
    F0, F1, F2 = F[0], F[1], F[2]
    has_f = F0 != 0.0 or F1 != 0.0 or F2 != 0.0
    torque[0], torque[1], torque[2] = applied_torque(tau0, tau1, tau2, t_s, disturbance_params,
                                                     has_disturbance, J, (F0, F1, F2), has_f)
    # H w = J M^-1 J^T w with w = u (+ F_h when it is measured): the observer is fed the
    # saturated input, the torque the arm really gets, so its Theta^ does not wind up
    if P[P_FORCE_KNOWN] and has_f and tau_saturated:
        t0 = tau0 + (j0 * F0 + j3 * F1 + j6 * F2)
        t1 = tau1 + (j1 * F0 + j4 * F1 + j7 * F2)
        t2 = tau2 + (j2 * F0 + j5 * F1 + j8 * F2)
    elif P[P_FORCE_KNOWN] and has_f:
        w0, w1, w2 = u0 + F0, u1 + F1, u2 + F2
        t0 = j0 * w0 + j3 * w1 + j6 * w2
        t1 = j1 * w0 + j4 * w1 + j7 * w2
        t2 = j2 * w0 + j5 * w1 + j8 * w2
    else:
        t0, t1, t2 = tau0, tau1, tau2
    Mi = S[S_MI:S_MI + 9]
    m0 = Mi[0] * t0 + Mi[1] * t1 + Mi[2] * t2
    m1 = Mi[3] * t0 + Mi[4] * t1 + Mi[5] * t2
    m2 = Mi[6] * t0 + Mi[7] * t1 + Mi[8] * t2
    v0 = j0 * m0 + j1 * m1 + j2 * m2 + S[S_F]
    v1 = j3 * m0 + j4 * m1 + j5 * m2 + S[S_F + 1]
    v2 = j6 * m0 + j7 * m1 + j8 * m2 + S[S_F + 2]
    S[S_V], S[S_V + 1], S[S_V + 2] = v0, v1, v2
    aeso_update(z, gain_rows, obs_j, obs_consts, rec[R_Y], rec[R_Y + 1], rec[R_Y + 2], v0, v1, v2)
    for n in range(3):
        rec[R_FORCE_EXT + n] = F[n]
        rec[R_S + n] = ctx[C_S + n]
    rec[R_U], rec[R_U + 1], rec[R_U + 2] = u0, u1, u2
    rec[R_TAU], rec[R_TAU + 1], rec[R_TAU + 2] = tau0, tau1, tau2
    rec[R_U_ABS_MAX] = u_demand


@kernel
def _in_workspace(x, l3, w_min, w_max):
    """X_d with its wrist point (chi minus the last link along phi) moved radially into
    [w_min, w_max], and the part of its wrist velocity that points on out of [w_min, w_max]
    taken off its velocity; X_d itself inside. A reference held at the boundary with a
    velocity through it asked the arm to move on into the elbow's singularity: a stream that
    walked the reference there at 0.5 m/s made the slave diverge."""
    c, s = l3 * np.cos(x[2]), l3 * np.sin(x[2])
    wx, wy = x[0] - c, x[1] - s
    r = np.sqrt(wx * wx + wy * wy)
    if r <= w_max and r >= w_min:
        return x
    if r > w_max:
        k = w_max / r
        nx, ny = wx / r, wy / r  # outwards
    elif r > 0.0:
        k = w_min / r
        nx, ny = -wx / r, -wy / r  # inwards
    else:
        wx, wy, k = 1.0, 0.0, w_min
        nx, ny = 0.0, 0.0
    # the wrist's velocity: the hand's minus the last link's turn
    out = (x[3] + s * x[5]) * nx + (x[4] - c * x[5]) * ny
    if out > 0.0:
        return (wx * k + c, wy * k + s, x[2], x[3] - out * nx, x[4] - out * ny, x[5])
    return (wx * k + c, wy * k + s, x[2], x[3], x[4], x[5])


@kernel
def _clamp(v, limit):
    """v saturated to [-limit, limit]; v itself (bit for bit, NaN too) inside."""
    if v > limit:
        return limit
    if v < -limit:
        return -limit
    return v


@kernel
def side_truth(ddq, S, rec):
    """theta_true = chi'' - v with chi'' = J q'' + J' q', from DART's q'' after the step.

    Parameters
    ----------
    ddq : ndarray, shape (3,)
        Joint accelerations q'' of DART's step (rad/s^2).
    S : ndarray, shape (S_SIZE,)
        The side's state, float64, indexed by the ``S_*`` constants: the step's J, J' q' and v.
    rec : ndarray, shape (RECORD_SIZE,)
        The step's record: theta_true (m/s^2, m/s^2, rad/s^2) written.
    """
    a0, a1, a2 = ddq[0], ddq[1], ddq[2]
    J = S[S_J:S_J + 9]
    rec[R_THETA_TRUE] = J[0] * a0 + J[1] * a1 + J[2] * a2 + S[S_JD] - S[S_V]
    rec[R_THETA_TRUE + 1] = J[3] * a0 + J[4] * a1 + J[5] * a2 + S[S_JD + 1] - S[S_V + 1]
    rec[R_THETA_TRUE + 2] = J[6] * a0 + J[7] * a1 + J[8] * a2 + S[S_JD + 2] - S[S_V + 2]
