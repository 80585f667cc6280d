"""THE zero-order-hold double-integrator model of safesec (paper (II.9)), for any number of axes.

State ordering (DESIGN.md): position/velocity pairs per axis, x = [p_1, v_1, p_2, v_2, ...]
(north, east[, down]); input u = [a_1, a_2, ...]; output y = C x = [p_1, p_2, ...]. Per axis the
continuous model p'' = a held constant over one step dt gives exactly

    A_axis = [[1, dt], [0, 1]],    B_axis = [[dt^2 / 2], [dt]]                          (II.9)

and A = kron(I_axes, A_axis), B = kron(I_axes, B_axis), C = kron(I_axes, [1, 0]).

    A, B = double_integrator(0.1)             # the paper's 2D quadrotor
    C = position_output(2)
    zoh_mismatch(A, B, 0.1)                   # None: consistent; else a one-line reason
    detect_double_integrator(A, B)            # 0.1: the dt these matrices are the ZOH of, or None

Other copies of the same matrices still to be switched to this module by the lead:
``guard/loop.py`` ``_double_integrator`` and ``sim/vehicle/dynamics.py`` ``zoh_matrices``.

The response-lag model (``model.kind = "lag_double_integrator"``). A multicopter does not apply an
acceleration setpoint instantly: PX4 reaches it through its attitude loop, which is close to a
first-order response. Per axis the state is [p, v, a] (a = the achieved acceleration) with

    p' = v,   v' = a,   a' = (u - a) / tau                                  (first-order response)

i.e. A_c = [[0, 1, 0], [0, 0, 1], [0, 0, -1/tau]], B_c = [0, 0, 1/tau]'. Its exact ZOH over dt is the
block of expm([[A_c, B_c], [0, 0]] dt) (:func:`lag_integrator`, scipy.linalg.expm), which in closed
form, with x = dt / tau, phi = e^-x and a(s) = u + (a - u) e^(-s/tau) integrated twice, is

    A_axis = [[1, dt, tau^2 (x - 1 + phi)], [0, 1, tau (1 - phi)], [0, 0, phi]]
    B_axis = [dt^2/2 - tau^2 (x - 1 + phi), dt - tau (1 - phi), 1 - phi]'

(:func:`lag_closed_form`, numpy only: what the verifier compares A, B with). The state ordering is
the per-axis layout of DESIGN.md extended by one state per axis, x = [p_n, v_n, a_n, p_e, v_e, a_e
(, p_d, v_d, a_d)], so that A = kron(I_axes, A_axis) stays block diagonal per axis (the synthesis'
decoupled groups) and y = C x = [p_n, p_e(, p_d)] (:func:`lag_position_output`). With u = a held
the lag state does not move: A_axis [p, v, u] + B_axis u = the double integrator step.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "DOUBLE_INTEGRATOR",
    "LAG_DOUBLE_INTEGRATOR",
    "ZOH_TOL",
    "detect_double_integrator",
    "double_integrator",
    "is_double_integrator",
    "lag_closed_form",
    "lag_continuous",
    "lag_integrator",
    "lag_mismatch",
    "lag_position_output",
    "position_output",
    "pv_indices",
    "zoh_mismatch",
]

Array = NDArray[np.float64]

#: The ``model.kind`` naming this model in specs and certificates.
DOUBLE_INTEGRATOR = "double_integrator"
#: The ``model.kind`` of the response-lag model (state [p, v, a] per axis).
LAG_DOUBLE_INTEGRATOR = "lag_double_integrator"
#: A, B match the ZOH of dt when max |entry error| <= ZOH_TOL * max(1, dt) (JSON keeps floats exact,
#: so any honest file is off by rounding only).
ZOH_TOL = 1e-9


def double_integrator(dt: float, axes: int = 2) -> tuple[Array, Array]:
    """(A, B) of the exact ZOH double integrator (II.9), state [p_1, v_1, p_2, v_2, ...].

    dt = 0 gives (I, 0), which the guard's apply-offset prediction uses. Raises ValueError unless dt
    is finite and >= 0 and axes >= 1 (a certified model needs dt > 0: :func:`zoh_mismatch`)."""
    if isinstance(dt, bool) or not isinstance(dt, int | float) or not (math.isfinite(dt) and dt >= 0):
        raise ValueError(f"double integrator: dt must be a finite number >= 0, got {dt!r}")
    if isinstance(axes, bool) or not isinstance(axes, int) or axes < 1:
        raise ValueError(f"double integrator: axes must be an integer >= 1, got {axes!r}")
    a = np.array([[1.0, dt], [0.0, 1.0]])
    b = np.array([[dt * dt / 2.0], [dt]])
    eye = np.eye(axes)
    return np.kron(eye, a), np.kron(eye, b)


def position_output(axes: int = 2) -> Array:
    """C with y = C x = the positions [p_1, p_2, ...] (the intruder observes positions)."""
    return np.kron(np.eye(axes), np.array([[1.0, 0.0]]))


def zoh_mismatch(A: Array, B: Array, dt: float, tol: float = ZOH_TOL) -> str | None:
    """None if (A, B) is the ZOH double integrator of ``dt``, else a one-line reason."""
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    if A.ndim != 2 or A.shape[0] != A.shape[1] or A.shape[0] % 2:
        return f"A is {'x'.join(map(str, A.shape))}, a double integrator needs 2*axes x 2*axes"
    if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
        return f"dt must be a finite number > 0, got {dt!r}"
    axes = A.shape[0] // 2
    if B.shape != (2 * axes, axes):
        return f"B is {'x'.join(map(str, B.shape))}, a {axes}-axis double integrator needs {2 * axes}x{axes}"
    try:
        A0, B0 = double_integrator(dt, axes)
    except ValueError as err:
        return str(err)
    off = max(float(np.max(np.abs(A - A0))), float(np.max(np.abs(B - B0))))
    if not off <= tol * max(1.0, dt):
        found = detect_double_integrator(A, B)
        hint = f" (they are the ZOH of dt = {found:g})" if found is not None else ""
        return f"A, B are not the ZOH double integrator of dt = {dt:g}: off by {off:.3g}{hint}"
    return None


def is_double_integrator(A: Array, B: Array, dt: float, tol: float = ZOH_TOL) -> bool:
    """(A, B) is the ZOH double integrator of ``dt`` (see :func:`zoh_mismatch` for the reason)."""
    return zoh_mismatch(A, B, dt, tol) is None


def detect_double_integrator(A: Array, B: Array, tol: float = ZOH_TOL) -> float | None:
    """The dt of which (A, B) is the ZOH double integrator, or None if they are not one for any dt."""
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    if A.ndim != 2 or A.shape[0] != A.shape[1] or A.shape[0] < 2 or A.shape[0] % 2:
        return None
    h = float(A[0, 1])
    if not (math.isfinite(h) and h > 0):
        return None
    return h if _matches(A, B, h, tol) else None


def _matches(A: Array, B: Array, dt: float, tol: float) -> bool:
    """True if (A, B) equals the ZOH of dt within tol (no reason text; used by detection)."""
    axes = A.shape[0] // 2
    if B.shape != (2 * axes, axes):
        return False
    A0, B0 = double_integrator(dt, axes)
    err = max(float(np.max(np.abs(A - A0))), float(np.max(np.abs(B - B0))))
    return err <= tol * max(1.0, dt)


# --------------------------------------------------------------------------- response-lag model


def _check_lag_args(dt: float, tau: float, axes: int) -> None:
    for name, v in (("dt", dt), ("tau", tau)):
        if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and v > 0):
            raise ValueError(f"lag model: {name} must be a finite number > 0, got {v!r}")
    if isinstance(axes, bool) or not isinstance(axes, int) or axes < 1:
        raise ValueError(f"lag model: axes must be an integer >= 1, got {axes!r}")


def lag_continuous(tau: float, axes: int = 2) -> tuple[Array, Array]:
    """(A_c, B_c) of p' = v, v' = a, a' = (u - a) / tau per axis, state [p, v, a] per axis."""
    _check_lag_args(1.0, tau, axes)
    ac = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0 / tau]])
    bc = np.array([[0.0], [0.0], [1.0 / tau]])
    eye = np.eye(axes)
    return np.kron(eye, ac), np.kron(eye, bc)


def lag_integrator(dt: float, tau: float, axes: int = 2) -> tuple[Array, Array]:
    """(A, B) of the exact ZOH of the lag model over dt: expm of the augmented matrix
    [[A_c, B_c], [0, 0]] dt (scipy.linalg.expm), computed per axis and repeated with kron.
    Raises ValueError unless dt, tau > 0 finite and axes >= 1."""
    from scipy.linalg import expm

    _check_lag_args(dt, tau, axes)
    ac, bc = lag_continuous(tau, 1)
    aug = np.zeros((4, 4))
    aug[:3, :3], aug[:3, 3:] = ac, bc
    e = expm(aug * dt)
    eye = np.eye(axes)
    return np.kron(eye, e[:3, :3]), np.kron(eye, e[:3, 3:])


def lag_closed_form(dt: float, tau: float, axes: int = 2) -> tuple[Array, Array]:
    """The same (A, B) in closed form (module docstring), numpy only; equal to :func:`lag_integrator`
    to rounding (tested). The verifier compares a certificate's A, B with this."""
    _check_lag_args(dt, tau, axes)
    x = dt / tau
    one_m_phi = -math.expm1(-x)  # 1 - e^-x without cancellation
    phi = 1.0 - one_m_phi
    pa = tau * tau * (x - one_m_phi)  # tau^2 (x - 1 + phi) >= 0
    va = tau * one_m_phi
    a = np.array([[1.0, dt, pa], [0.0, 1.0, va], [0.0, 0.0, phi]])
    b = np.array([[dt * dt / 2.0 - pa], [dt - va], [one_m_phi]])
    eye = np.eye(axes)
    return np.kron(eye, a), np.kron(eye, b)


def pv_indices(kind: str | None, n: int) -> list[int]:
    """The state components that are [p_1, v_1, p_2, v_2, ...] (the double integrator's layout, what
    AI stand-ins and the vehicle's position/velocity telemetry are in): all of them for a double
    integrator, the first two of every [p, v, a] triple for the lag model."""
    if kind == LAG_DOUBLE_INTEGRATOR and n % 3 == 0:
        return [i for i in range(n) if i % 3 != 2]
    return list(range(n))


def lag_position_output(axes: int = 2) -> Array:
    """C with y = C x = the positions of the lag model's state [p_1, v_1, a_1, p_2, ...]."""
    return np.kron(np.eye(axes), np.array([[1.0, 0.0, 0.0]]))


def lag_mismatch(A: Array, B: Array, dt: float, tau: float, tol: float = ZOH_TOL) -> str | None:
    """None if (A, B) is the ZOH lag model of (dt, tau) (:func:`lag_closed_form`), else a reason."""
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    if A.ndim != 2 or A.shape[0] != A.shape[1] or A.shape[0] % 3 or A.shape[0] == 0:
        return f"A is {'x'.join(map(str, A.shape))}, a lag model needs 3*axes x 3*axes"
    axes = A.shape[0] // 3
    if B.shape != (3 * axes, axes):
        return f"B is {'x'.join(map(str, B.shape))}, a {axes}-axis lag model needs {3 * axes}x{axes}"
    try:
        A0, B0 = lag_closed_form(dt, tau, axes)
    except ValueError as err:
        return str(err)
    off = max(float(np.max(np.abs(A - A0))), float(np.max(np.abs(B - B0))))
    if not off <= tol * max(1.0, dt):
        return f"A, B are not the ZOH lag model of dt = {dt:g}, tau = {tau:g}: off by {off:.3g}"
    return None
