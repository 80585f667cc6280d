"""guard/axes.py: which layout the vehicle link serves for a certificate, the one-line refusals,
and the certificate coordinates of a LOCAL_POSITION_NED; guard.run.cli.flight_axes' flag checks."""

from __future__ import annotations

import numpy as np
import pytest

from certificates import load_certificate
from certificates.errors import ConfigError
from certificates.format import with_changes
from guard.decide.axes import DEFAULT_REFERENCE_ALTITUDE_M, Axes, vehicle_axes
from guard.run.cli import flight_axes
from guard.run.config import GuardConfig

C2 = load_certificate("quadrotor_2d")
C3 = load_certificate("quadrotor_3d")


def test_the_shipped_certificates_are_served() -> None:
    a2, a3 = vehicle_axes(C2), vehicle_axes(C3)
    assert (a2.count, a2.n, a2.m, a2.type_mask, a2.z_ref) == (2, 4, 2, 3387, None)
    assert (a3.count, a3.n, a3.m, a3.type_mask) == (3, 6, 3, 3135)
    assert a3.reference_altitude == DEFAULT_REFERENCE_ALTITUDE_M == 10.0  # quadrotor_3d's description
    assert "reference altitude 10 m" in C3.description
    assert vehicle_axes(C3, 25.0).z_ref == -25.0


def test_state_mapping_is_exact_and_p_d_is_from_the_reference() -> None:
    a3 = Axes(3, -10.0)
    x = a3.state(1.0, 0.5, -2.0, 0.25, -9.5, -0.125)
    assert x.tolist() == [1.0, 0.5, -2.0, 0.25, 0.5, -0.125]  # p_d = z - z_ref: 0.5 m below the reference
    assert a3.z_of(0.5) == -9.5
    assert Axes(2).state(1.0, 0.5, -2.0, 0.25, -9.5, -0.125).tolist() == [1.0, 0.5, -2.0, 0.25]
    with pytest.raises(ValueError):
        Axes(2).z_of(0.0)


def test_a_coupled_model_or_other_outputs_are_refused_in_one_line() -> None:
    A = np.array(C2.A)
    A[0, 2] = 0.01  # north position driven by east
    coupled = with_changes(C2, **{"model.A": A})
    C = np.array(C2.C)
    C[1] = [0.0, 0.0, 0.0, 1.0]  # outputs v_e instead of p_e
    velocity_out = with_changes(C2, **{"model.C": C})
    for cert, why in ((coupled, "couples the axes"), (velocity_out, "output is not the positions")):
        with pytest.raises(ConfigError, match=why) as err:
            vehicle_axes(cert)
        assert "\n" not in str(err.value) and "n = 4 (planar, altitude held) or n = 6" in str(err.value)


def test_reference_altitude_flags() -> None:
    with pytest.raises(ConfigError, match=r"planar.*--reference-altitude"):
        vehicle_axes(C2, 10.0)
    for bad in (0.0, -3.0, float("nan"), 501.0):
        with pytest.raises(ConfigError, match="reference_altitude must be in"):
            vehicle_axes(C3, bad)
    with pytest.raises(ConfigError, match="reference-altitude must be in"):
        GuardConfig(reference_altitude=-1.0, insecure=True)
    assert "reference_altitude" not in GuardConfig(insecure=True).to_json()  # planar options unchanged
    assert GuardConfig(reference_altitude=12.0, insecure=True).to_json()["reference_altitude"] == 12.0


def test_flight_axes_refuses_planar_flags_for_a_3_axis_certificate() -> None:
    assert flight_axes(GuardConfig(insecure=True, hold_z=-8.0), C2).count == 2
    with pytest.raises(ConfigError, match="hold-z does not apply"):
        flight_axes(GuardConfig(insecure=True, hold_z=-8.0), C3)
    ok = GuardConfig(insecure=True, arm=True, takeoff_alt=12.0, reference_altitude=12.0)
    assert flight_axes(ok, C3).reference_altitude == 12.0
    with pytest.raises(ConfigError, match="takeoff-alt 5 m is not the reference altitude 10 m"):
        flight_axes(GuardConfig(insecure=True, arm=True, takeoff_alt=5.0), C3)


def test_with_home_keeps_p_d_zero_at_the_reference_height_above_home() -> None:
    from guard.decide.axes import Axes

    axes = Axes(3, z_ref=-10.0).with_home(2.0)  # HOME_POSITION z = 2: the EKF origin is 2 m above home
    assert axes.z_ref == -8.0 and axes.home_z == 2.0
    assert axes.state(0, 0, 0, 0, 2.0 - 10.0, 0)[4] == 0.0  # 10 m above home: p_d = 0
    assert axes.z_of(0.0) == -8.0
    assert axes.with_home(0.0).z_ref == -10.0  # back to the origin at home
    assert Axes(2).with_home(2.0).z_ref is None
