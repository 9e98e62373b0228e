"""The context a control law's kernel reads and writes: one float64 array per side.

A controller kind's kernel is ``kernel(params, state, ctx)`` (``common.kinds.ControllerKind``).
Before it runs, the side's step has written into ``ctx``:

- ``x_hat`` (6): the side's estimate (chi^, chi_dot^) at j (m, m, rad; m/s, m/s, rad/s);
- ``x_d``, ``x_d_next`` (6 each): the reference at j and j + 1, inside the workspace (the safe
  state's held pose while the side is safe);
- ``J_inv`` (9, row-major): the inverse task Jacobian; ``M`` (9, row-major): the nominal joint
  mass matrix (kg m^2); M_o = J^-T M J^-1 is the nominal task inertia;
- ``f`` (3): the nominal task drift J' q' - J M^-1 C q' of (5)-(7);
- ``theta_hat`` (3): the observer's lumped disturbance estimate Theta^;
- ``gravity_task`` (3): the nominal task-space gravity J^-T g (N, N, N m), only for a kind with
  ``needs_gravity`` (zeros otherwise).

The kernel writes ``u`` (3): the task force it asks for (N, N, N m, before the actuator limits),
and ``s`` (3): what the side reports as its sliding variable (the law's own error measure).
"""
from __future__ import annotations

C_X_HAT, C_X_D, C_X_D_NEXT, C_J_INV, C_M, C_F, C_THETA_HAT, C_GRAVITY, C_U, C_S = (
    0, 6, 12, 18, 27, 36, 39, 42, 45, 48)
CONTEXT_SIZE = 51
