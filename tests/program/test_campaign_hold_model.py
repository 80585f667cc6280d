"""``safesec campaign --loss-timeout S --hold-model px4``: the dead-man arm checks PX4's own braking
(guard/decide/deadman.py, kind "px4") instead of the sim's law, with the same MPC_ACC_HOR; PX4 brakes
further: on these seeded runs the gate rejects more and accepts less. Small and in-process."""

from __future__ import annotations

from sim.program.campaign import run_campaign
from sim.program.chunks import _deadman, deadman_hold


def test_the_hold_model_reaches_the_dead_man_check() -> None:
    assert deadman_hold("sim").kind == "sim" and deadman_hold("px4").kind == "px4"
    assert deadman_hold("px4").brake_accel == deadman_hold("sim").brake_accel  # only the law differs
    assert _deadman("quadrotor_2d", 1.0, "px4").hold.kind == "px4"
    assert _deadman("quadrotor_2d", 1.0).hold.kind == "sim"


def test_px4_hold_rejects_more_on_seeded_runs() -> None:
    res = {hm: run_campaign("quadrotor_2d", "tracker", 6, 120, 0, ("paper",), quiet=True, loss_timeout=1.0,
                            hold_model=hm) for hm in ("sim", "px4")}
    assert res["sim"]["deadman_hold_model"] == "sim" and res["px4"]["deadman_hold_model"] == "px4"
    out = {hm: r["guarded_deadman"] for hm, r in res.items()}
    assert out["px4"]["deadman_rejected_pct"] >= out["sim"]["deadman_rejected_pct"] > 0.0
    assert out["px4"]["accepted_pct"] <= out["sim"]["accepted_pct"]
    assert out["px4"]["safe_pct"] == out["sim"]["safe_pct"] == 100.0
