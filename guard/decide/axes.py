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

Any other certificate (n not 4 or 6, m != n / 2, a model whose A, B, C couple the axes or whose C
is not the positions) is refused in one line by :func:`vehicle_axes` (ConfigError, exit 2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from certificates.errors import ConfigError
from certificates.format import Certificate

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
    """The axes layout of one flight: ``count`` 2 or 3; ``z_ref`` the NED z of p_d = 0 (3 axes)."""

    count: int
    z_ref: float | None = None
    #: local NED z of home (HOME_POSITION z; 0 when the EKF origin is home): :meth:`with_home`
    home_z: float = 0.0

    @property
    def n(self) -> int:
        return 2 * self.count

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
    if isinstance(model, dict) and model.get("kind") == "lag_double_integrator":
        raise ConfigError(f"certificate {cert.name}: a response-lag model (state [p, v, a] per axis); the vehicle "
                          f"link does not fly it yet ({serves}, position/velocity pairs); it is certified and "
                          "runs in campaign (--budget) and the Supervisor API")
    if n not in (4, 6):
        raise ConfigError(f"certificate {cert.name}: n = {n}, {serves}")
    axes = n // 2
    if m != axes:
        raise ConfigError(f"certificate {cert.name}: n = {n} with m = {m} inputs, {serves} with m = n / 2 "
                          "(one acceleration per axis)")
    A, B, C = (np.asarray(v, dtype=np.float64) for v in (cert.A, cert.B, cert.C))
    C_pos = np.kron(np.eye(axes), np.array([[1.0, 0.0]]))
    if not (_axis_blocks(A, 2, 2, axes) and _axis_blocks(B, 2, 1, axes)):
        raise ConfigError(f"certificate {cert.name}: the model couples the axes; {serves}, "
                          "as position/velocity pairs per axis")
    if C.shape != C_pos.shape or not np.array_equal(C, C_pos):
        raise ConfigError(f"certificate {cert.name}: the output is not the positions (C = [1 0] per axis); "
                          f"{serves}")
    if axes == 2:
        if reference_altitude is not None:
            raise ConfigError(f"certificate {cert.name} is planar (n = 4, altitude held): --reference-altitude "
                              "applies to a 3-axis certificate only (use --hold-z)")
        return Axes(2)
    ref = DEFAULT_REFERENCE_ALTITUDE_M if reference_altitude is None else reference_altitude
    if isinstance(ref, bool) or not isinstance(ref, int | float) or not math.isfinite(ref) or not 0.0 < ref <= 500.0:
        raise ConfigError(f"config: reference_altitude must be in (0, 500] m, got {ref!r}")
    return Axes(3, -float(ref))
