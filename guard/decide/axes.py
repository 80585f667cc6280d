"""Which axes the vehicle link serves for a certificate, and the certificate coordinates of a
LOCAL_POSITION_NED (DESIGN.md, "Conventions"). Pure: no IO.

Two layouts, both position/velocity pairs per axis (the one model of :mod:`certificates.model`):

* 2 axes (n = 4, m = 2): x = [p_n, v_n, p_e, v_e], u = [a_n, a_e]; the altitude is held by the
  guard with a z position setpoint (SET_POSITION_TARGET_LOCAL_NED type_mask 3387);
* 3 axes (n = 6, m = 3): x = [p_n, v_n, p_e, v_e, p_d, v_d], u = [a_n, a_e, a_d], with
  p_d = z - z_ref (z: LOCAL_POSITION_NED's down coordinate; z_ref = -(reference altitude above
  home), so p_d = 0 at the reference altitude and p_d > 0 below it) and v_d = vz; the vertical
  axis is guarded too and commanded by acceleration (type_mask 3135; PX4's acceleration
  setpoints are gravity-compensated: a_d = 0 is hover).

A response-lag certificate (``model.kind = "lag_double_integrator"``, :mod:`certificates.model`)
has the same two layouts with the achieved acceleration a per axis added: n = 6 (planar, altitude
held), x = [p_n, v_n, a_n, p_e, v_e, a_e], or n = 9 (three axes) with [p_d, v_d, a_d]. The vehicle
reports p and v only; the guard knows a from its own applied inputs through the model
(:mod:`guard.decide.lag`), so :meth:`Axes.state` stays the position/velocity pairs of the
telemetry and :meth:`Axes.certificate_state` puts a in (``lag_tau``: the model's tau).

Any other certificate (n not 4 or 6 (6 or 9 with the lag), m != the number of axes, a model whose A,
B, C couple the axes or whose C is not the positions) is refused in one line by
:func:`vehicle_axes` (ConfigError, exit 2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from certificates.errors import ConfigError
from certificates.format import Certificate
from certificates.model import lag_mismatch

__all__ = [
    "DEFAULT_REFERENCE_ALTITUDE_M",
    "TYPE_MASK_ACCEL_XYZ",
    "TYPE_MASK_ACCEL_XY_POS_Z",
    "Axes",
    "vehicle_axes",
]

Array = NDArray[np.float64]

#: SET_POSITION_TARGET_LOCAL_NED type_mask: use z position and x/y acceleration (2 axes).
TYPE_MASK_ACCEL_XY_POS_Z = 3387
#: SET_POSITION_TARGET_LOCAL_NED type_mask: use x/y/z acceleration (3 axes; MAVSDK's set_acceleration_ned).
TYPE_MASK_ACCEL_XYZ = 3135
#: Reference altitude above home (m) that a three-axis certificate's p_d is measured from when the
#: log or the command line does not say: the value certificates/data/quadrotor_3d.json's description
#: states (p_d = 0 there).
DEFAULT_REFERENCE_ALTITUDE_M = 10.0


@dataclass(frozen=True)
class Axes:
    """The axes layout of one flight: ``count`` 2 or 3; ``z_ref`` the NED z of p_d = 0 (3 axes);
    ``lag_tau`` the response lag's tau of a lag certificate (state [p, v, a] per axis), else None."""

    count: int
    z_ref: float | None = None
    #: local NED z of home (HOME_POSITION z; 0 when the EKF origin is home): :meth:`with_home`
    home_z: float = 0.0
    lag_tau: float | None = None

    @property
    def lag(self) -> bool:
        return self.lag_tau is not None

    @property
    def n(self) -> int:
        """The certificate's state dimension (3 per axis with the lag, else 2)."""
        return (3 if self.lag else 2) * self.count

    @property
    def pv_n(self) -> int:
        """The dimension of the telemetry state :meth:`state` (position/velocity pairs)."""
        return 2 * self.count

    def certificate_state(self, x_pv: Array, a: Array | None = None) -> Array:
        """The certificate state of a telemetry state: x_pv itself, or with the lag [p, v, a] per axis
        (``a``: the achieved acceleration per axis, :class:`guard.decide.lag.LagTracker`)."""
        pv = np.asarray(x_pv, dtype=np.float64).reshape(-1)
        if not self.lag:
            return pv
        if a is None:
            raise ValueError("a lag certificate's state needs the achieved acceleration")
        acc = np.asarray(a, dtype=np.float64).reshape(-1)
        out = np.empty(3 * self.count)
        out[0::3], out[1::3], out[2::3] = pv[0::2], pv[1::2], acc
        return out

    def pv_of(self, x: Array) -> Array:
        """The position/velocity pairs of a certificate state (the telemetry layout)."""
        v = np.asarray(x, dtype=np.float64).reshape(-1)
        if not self.lag:
            return v
        return np.asarray(v[[i for i in range(v.size) if i % 3 != 2]])

    @property
    def m(self) -> int:
        return self.count

    @property
    def vertical(self) -> bool:
        return self.count == 3

    @property
    def type_mask(self) -> int:
        return TYPE_MASK_ACCEL_XYZ if self.vertical else TYPE_MASK_ACCEL_XY_POS_Z

    @property
    def reference_altitude(self) -> float | None:
        """Metres above the local origin of p_d = 0, i.e. -z_ref (None for 2 axes): the reference
        altitude above home when home is the origin, shifted by :attr:`home_z` otherwise."""
        return None if self.z_ref is None else -self.z_ref

    def with_home(self, home_z: float) -> Axes:
        """The same layout with home at local z ``home_z`` (PX4's HOME_POSITION z: the EKF origin need
        not be home): p_d = 0 stays at the same height above *home*."""
        if not math.isfinite(home_z):
            raise ValueError(f"home z must be finite, got {home_z!r}")
        if self.z_ref is None:
            return replace(self, home_z=float(home_z))
        return replace(self, z_ref=self.z_ref - self.home_z + float(home_z), home_z=float(home_z))

    def state(self, p_n: float, v_n: float, p_e: float, v_e: float, z: float, vz: float) -> Array:
        """The certificate state of one LOCAL_POSITION_NED (values as received, float32 exact)."""
        if self.z_ref is None:
            return np.array([p_n, v_n, p_e, v_e], dtype=np.float64)
        return np.array([p_n, v_n, p_e, v_e, float(z) - self.z_ref, vz], dtype=np.float64)

    def z_of(self, p_d: float) -> float:
        """NED z of a certificate p_d (3 axes)."""
        if self.z_ref is None:
            raise ValueError("a 2-axis layout has no p_d")
        return self.z_ref + float(p_d)


def _axis_blocks(a: Array, rows: int, cols: int, axes: int) -> bool:
    """True iff ``a`` (axes*rows x axes*cols) is zero outside its per-axis diagonal blocks."""
    mask = np.kron(np.eye(axes), np.ones((rows, cols))) == 0.0
    return bool(np.all(a[mask] == 0.0))


def vehicle_axes(cert: Certificate, reference_altitude: float | None = None) -> Axes:
    """The layout the vehicle link serves for ``cert``; ConfigError (one line) if it cannot.

    ``reference_altitude``: metres above home of p_d = 0 for a 3-axis certificate (None: the
    default :data:`DEFAULT_REFERENCE_ALTITUDE_M`); given for a 2-axis certificate it is refused (the
    altitude is held there, not guarded, and a silently ignored flag would mislead).
    """
    n, m = cert.n, cert.m
    serves = "the vehicle link serves n = 4 (planar, altitude held) or n = 6 (north, east, down)"
    model = cert.raw.get("model")
    lag_tau: float | None = None
    per = 2
    if isinstance(model, dict) and model.get("kind") == "lag_double_integrator":
        serves = ("the vehicle link serves a response-lag model with n = 6 (planar, altitude held) or n = 9 "
                  "(north, east, down)")
        tau = model.get("tau")
        if isinstance(tau, bool) or not isinstance(tau, int | float) or not (math.isfinite(tau) and tau > 0):
            raise ConfigError(f"certificate {cert.name}: model.tau must be a finite number > 0, got {tau!r}")
        if n not in (6, 9):
            raise ConfigError(f"certificate {cert.name}: n = {n}, {serves}")
        lag_tau, per = float(tau), 3
        why = lag_mismatch(np.asarray(cert.A, np.float64), np.asarray(cert.B, np.float64), cert.dt, lag_tau)
        if why is not None:
            raise ConfigError(f"certificate {cert.name}: {why}")
    elif n not in (4, 6):
        raise ConfigError(f"certificate {cert.name}: n = {n}, {serves}")
    axes = n // per
    if m != axes:
        raise ConfigError(f"certificate {cert.name}: n = {n} with m = {m} inputs, {serves} with one acceleration "
                          "per axis")
    A, B, C = (np.asarray(v, dtype=np.float64) for v in (cert.A, cert.B, cert.C))
    row = np.zeros((1, per))
    row[0, 0] = 1.0
    C_pos = np.kron(np.eye(axes), row)
    if not (_axis_blocks(A, per, per, axes) and _axis_blocks(B, per, 1, axes)):
        raise ConfigError(f"certificate {cert.name}: the model couples the axes; {serves}, "
                          "per axis")
    if C.shape != C_pos.shape or not np.array_equal(C, C_pos):
        raise ConfigError(f"certificate {cert.name}: the output is not the positions (C = [1 0{' 0' * (per - 2)}] "
                          f"per axis); {serves}")
    if axes == 2:
        if reference_altitude is not None:
            raise ConfigError(f"certificate {cert.name} is planar (altitude held): --reference-altitude "
                              "applies to a 3-axis certificate only (use --hold-z)")
        return Axes(2, lag_tau=lag_tau)
    ref = DEFAULT_REFERENCE_ALTITUDE_M if reference_altitude is None else reference_altitude
    if isinstance(ref, bool) or not isinstance(ref, int | float) or not math.isfinite(ref) or not 0.0 < ref <= 500.0:
        raise ConfigError(f"config: reference_altitude must be in (0, 500] m, got {ref!r}")
    return Axes(3, -float(ref), lag_tau=lag_tau)
