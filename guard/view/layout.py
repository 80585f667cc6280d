"""The Foxglove layout shipped as ``guard/view/data/foxglove_layout.json``: a 3D panel on the scene
channels (:mod:`guard.view.scene`), plots of the barriers B and B_O of each step (paper,
(III.1) and (III.7); accept only where both are <= 0), the positions of the state (p_n, p_e and,
for a three-axis certificate, p_d about the reference altitude: the altitude band), the verdict and
the events. One layout for 2-D and 3-D certificates (the p_d series is empty for a planar one).

Built with the foxglove-sdk's own layout model (``foxglove.layouts``), so the file is the SDK's
layout format; :func:`layout_json` is the file's content (tests/guard/view/test_foxglove.py checks the
shipped file against it). Regenerate with ``python -m guard.view.layout > guard/view/data/foxglove_layout.json``.

A response-lag certificate (state [p, v, a] per axis) has its positions at x[0], x[3] (, x[6]) and the
achieved accelerations at x[2], x[5] (, x[8]): ``layout_json(lag=True)``, shipped as
``foxglove_layout_lag.json`` (``python -m guard.view.layout --lag``), plots those instead.
"""

from __future__ import annotations

import json
from importlib import resources
from typing import Any

from guard.decide.step import GUARD_VERDICTS
from guard.view.scene import LOG_TOPIC, PATH_TOPIC, SCENE_TOPIC, WITNESS_PATH_TOPIC

__all__ = ["LAYOUT_FILE", "LAYOUT_FILE_LAG", "layout_json", "shipped_layout"]

LAYOUT_FILE = "foxglove_layout.json"
#: The layout for response-lag certificates ([p, v, a] per axis).
LAYOUT_FILE_LAG = "foxglove_layout_lag.json"
_VERDICT_COLORS = {
    "accepted": "#2ca02c",
    "rejected_safety": "#d62728",
    "rejected_security": "#9467bd",
    "rejected_invalid": "#ff7f0e",
    "no_proposal": "#7f7f7f",
    "not_covered": "#8c564b",
}


def _plot(title: str, series: list[tuple[str, str]]) -> Any:
    """A plot panel of the given (message path, label) series, with its legend."""
    import foxglove.layouts as fl

    return fl.PlotPanel(title=title, config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=v, label=label) for v, label in series], show_legend=True))


def layout_json(lag: bool = False) -> str:
    """The layout (JSON text, sorted keys, one trailing newline); ``lag``: for a response-lag
    certificate's state layout."""
    import foxglove.layouts as fl

    three_d = fl.ThreeDeePanel(
        title="scene (world = ENU: x east, y north, z up)",
        config=fl.ThreeDeeConfig(
            follow_tf="world",
            topics={
                SCENE_TOPIC: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                PATH_TOPIC: fl.BaseRendererPosesTopicSettings(visible=True, type="line", line_width=0.2),
                WITNESS_PATH_TOPIC: fl.BaseRendererPosesTopicSettings(visible=True, type="line", line_width=0.1),
            },
        ),
    )
    barriers = _plot("barriers B (safety) and B_O (opacity): accepted only where both <= 0",
                     [("/guard/step.barrier", "B"), ("/guard/step.barrier_o", "B_O")])
    per = 3 if lag else 2
    positions = _plot(f"positions x[0] p_n, x[{per}] p_e, x[{2 * per}] p_d (three-axis certificates: about the "
                      "reference altitude)",
                      [(f"/guard/step.x[{i * per}]", name) for i, name in enumerate(("p_n", "p_e", "p_d"))])
    accels = _plot("achieved accelerations a_n x[2], a_e x[5], a_d x[8] (a_hat: from the guard's inputs, "
                   "ATTITUDE-checked)",
                   [(f"/guard/step.x[{3 * i + 2}]", name) for i, name in enumerate(("a_n", "a_e", "a_d"))])
    verdict = fl.StateTransitionsPanel(
        title="verdict",
        config=fl.StateTransitionsConfig(
            paths=[fl.StateTransitionsSeries(value="/guard/step.verdict", label="verdict")]
        ),
    )
    indicator = fl.IndicatorPanel(
        title="last verdict",
        config=fl.IndicatorConfig(
            path="/guard/step.verdict",
            style="background",
            rules=[
                fl.IndicatorRule(raw_value=v, operator="=", color=_VERDICT_COLORS.get(v, "#7f7f7f"), label=v)
                for v in GUARD_VERDICTS
            ],
            fallback_label="no step yet",
        ),
    )
    log = fl.LogPanel(title="events", config=fl.LogConfig(topic_to_render=LOG_TOPIC))
    right = fl.SplitContainer(
        direction="column",
        items=[
            fl.SplitItem(proportion=2, content=barriers),
            fl.SplitItem(proportion=2, content=positions),
            *([fl.SplitItem(proportion=2, content=accels)] if lag else []),
            fl.SplitItem(proportion=1, content=indicator),
            fl.SplitItem(proportion=1, content=verdict),
            fl.SplitItem(proportion=2, content=log),
        ],
    )
    layout = fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[fl.SplitItem(proportion=3, content=three_d), fl.SplitItem(proportion=2, content=right)],
        )
    )
    obj: Any = json.loads(layout.to_json())
    return json.dumps(obj, indent=1, sort_keys=True) + "\n"


def shipped_layout(lag: bool = False) -> str:
    """The layout file as shipped in the package (``guard/view/data``)."""
    name = LAYOUT_FILE_LAG if lag else LAYOUT_FILE
    return resources.files("guard.view").joinpath("data", name).read_text(encoding="utf-8")


if __name__ == "__main__":  # pragma: no cover - regenerates the shipped files
    import sys

    print(layout_json(lag="--lag" in sys.argv[1:]), end="")
