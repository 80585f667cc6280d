"""The Foxglove view of a response-lag certificate ([p, v, a] per axis): the scene draws the
positions, the shipped lag layout plots them and the achieved accelerations at their indices."""

from __future__ import annotations

import json

import pytest

from certificates import load_certificate
from guard.view.layout import layout_json, shipped_layout
from guard.view.scene import SceneBuilder


def test_the_shipped_lag_layout_is_the_built_one_and_plots_the_lag_indices() -> None:
    assert shipped_layout(lag=True) == layout_json(lag=True)
    text = shipped_layout(lag=True)
    for path in ("/guard/step.x[0]", "/guard/step.x[3]", "/guard/step.x[6]", "/guard/step.x[2]",
                 "/guard/step.x[5]", "/guard/step.x[8]"):
        assert path in text
    assert "/guard/step.x[4]" not in text  # a velocity on the lag layout
    assert json.loads(text)


@pytest.mark.parametrize("name", ["px4_lag_2d", "px4_lag_3d"])
def test_scene_draws_the_vehicle_at_the_lag_positions(name: str) -> None:
    cert = load_certificate(name)
    sb = SceneBuilder(cert)
    assert sb.idx == [0, 3, 6][: cert.m]
    assert [t for t, _ in sb.static(0.0)]
    x = [1.0, 0.5, 0.2, -2.0, 0.1, -0.3] + ([0.5, 0.1, 0.0] if cert.m == 3 else [])
    out = dict(sb.step({"k": 0, "t": 0.0, "x": x, "xhat": x, "verdict": "accepted", "u": [0.0] * cert.m},
                       z=-10.0))
    scene = out["/foxglove/scene"]
    vehicle = next(e for e in scene["entities"] if e["id"] == "vehicle")
    pos = (vehicle.get("cubes") or vehicle.get("spheres") or vehicle.get("models"))[0]["pose"]["position"]
    # world = ENU: x east, y north
    assert {pos["x"], pos["y"]} == {1.0, -2.0}
