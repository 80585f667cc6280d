"""Spec checking before any SDP: each failure one line naming the key, exit 2, nothing written."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from certificates import Box, ConfigError
from certificates.spec import box_difference, build_spec, check_spec, load_spec, read_spec, secret_cover_distance

SPEC = Path(__file__).parents[2] / "certificates" / "specs" / "quadrotor_2d.toml"
BASE: dict[str, Any] = tomllib.loads(SPEC.read_text(encoding="utf-8"))


def _variant(**changes: Any) -> dict[str, Any]:
    """The shipped spec with dotted keys replaced (value None deletes the key)."""
    obj = copy.deepcopy(BASE)
    for dotted, value in changes.items():
        keys = dotted.split(".")
        node = obj
        for k in keys[:-1]:
            node = node[k]
        if value is None:
            del node[keys[-1]]
        else:
            node[keys[-1]] = value
    return obj


def _rename(obj: dict[str, Any], table: str, old: str, new: str) -> dict[str, Any]:
    obj[table][new] = obj[table].pop(old)
    return obj


CASES: list[tuple[str, dict[str, Any], str]] = [
    ("typo", _rename(_variant(), "synthesis", "robust_w", "robust_W"),
     "spec: synthesis.robust_W: unknown key (did you mean 'robust_w'?)"),
    ("top typo", _rename(_variant(), "model", "dt", "DT"), "model.DT: unknown key (did you mean 'dt'?)"),
    ("coverage", _variant(**{"synthesis.coverage": 0.5}), "spec: synthesis.coverage: must be > 1"),
    ("kind", _variant(**{"model.kind": "quad"}), "spec: model.kind: unknown model kind 'quad'"),
    ("dt zero", _variant(**{"model.dt": 0}), "spec: model.dt: must be > 0, got 0"),
    ("dt negative", _variant(**{"model.dt": -0.1}), "spec: model.dt: must be > 0, got -0.1"),
    ("dt string", _variant(**{"model.dt": "0.1"}), "spec: model.dt: must be a number, got str"),
    ("delta", _variant(delta=0.5), "(II.7) fails: the secret start with output [0.5, -0.3] is 0.559"),
    ("x0 outside", _variant(**{"initial_set": [{"lower": [-101.0, 0, 0, 0], "upper": [0.0, 0, 0, 0]},
                                               BASE["initial_set"][1]]}),
     "spec: initial_set[0]: must lie inside the safe set"),
    ("secret outside", _variant(**{"secret_set": {"lower": [0.0, -0.85, -0.3, -3.5],
                                                  "upper": [0.5, 0.85, 0.3, 0.85]}}),
     "spec: secret_set: must lie inside the safe set"),
    ("C zero", _variant(**{"model.C": [[0.0] * 4, [0.0] * 4]}), "spec: model.C: must have full row rank 2, has rank 0"),
    ("C rank 1", _variant(**{"model.C": [[1.0, 0, 0, 0], [2.0, 0, 0, 0]]}),
     "model.C: must have full row rank 2, has rank 1"),
    ("zoh", _variant(**{"model.dt": 0.2, "model.A": [[1, 0.1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.1], [0, 0, 0, 1]]}),
     "spec: model.A/model.B: kind = 'double_integrator' needs the exact ZOH of dt"),
    ("rho", _variant(**{"synthesis.rho": 1.5}), "spec: synthesis.rho: must be > 0 and <= 1, got 1.5"),
    ("robust_w length", _variant(**{"synthesis.robust_w": [0.1, 0.1]}), "synthesis.robust_w: must have 4 numbers"),
    ("robust_w negative", _variant(**{"synthesis.robust_w": [0.1, -0.1, 0, 0]}), "synthesis.robust_w: must be >= 0"),
    ("solver", _variant(**{"synthesis.solver": "GUROBY"}), "spec: synthesis.solver: unknown solver 'GUROBY'"),
    ("relax", _variant(**{"synthesis.relax": "yes"}), "spec: synthesis.relax: must be true or false"),
    ("input box", _variant(**{"input_box": {"lower": [0.0, -2.0], "upper": [2.0, 2.0]}}),
     "spec: input_box: must contain 0 strictly"),
    ("missing", _variant(secret_set=None), "spec: secret_set: missing"),
    ("xhat0 on secret", _variant(**{"xhat0_set": {"lower": [-0.01, 0, -0.01, 0], "upper": [0.01, 0, 0.01, 0]}}),
     "spec: xhat0_set: must be strictly off secret_set"),
    ("axes", _variant(**{"model.axes": 0}), "spec: model.axes: must be an integer in 1..3"),
]


@pytest.mark.parametrize("obj, expected", [(o, e) for _, o, e in CASES], ids=[c[0] for c in CASES])
def test_check_spec_names_the_key_and_the_rule(obj: dict[str, Any], expected: str) -> None:
    problems = check_spec(obj)
    assert any(expected in p for p in problems), problems
    assert all("\n" not in p and p.startswith("spec: ") for p in problems)


def test_shipped_spec_has_no_problem_and_builds() -> None:
    assert check_spec(read_spec(SPEC)) == []
    spec = load_spec(SPEC)
    assert spec.kind == "double_integrator" and spec.solvers == ("CLARABEL",) and spec.relax
    assert spec.robust_w == (0.002, 0.01, 0.002, 0.01)


def test_load_spec_raises_one_line_config_error(tmp_path: Path) -> None:
    p = tmp_path / "s.json"
    p.write_text(json.dumps(_variant(**{"synthesis.rho": 2, "synthesis.coverage": 0.5})))
    with pytest.raises(ConfigError) as info:
        load_spec(p)
    text = str(info.value)
    assert "\n" not in text and "synthesis.rho: must be" in text and "and 1 more" in text


def _synth(spec: Path, out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "sim", "cert", "synth", str(spec), "-o", str(out), *extra],
                          capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("obj, expected", [(o, e) for _, o, e in CASES[:9]], ids=[c[0] for c in CASES[:9]])
def test_cli_exits_2_with_one_line_per_problem_and_writes_nothing(
        tmp_path: Path, obj: dict[str, Any], expected: str) -> None:
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps(obj))
    out = tmp_path / "out.json"
    r = _synth(spec, out)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert any(expected in line for line in lines), r.stderr
    assert "Traceback" not in r.stderr and all(line.startswith("safesec cert") for line in lines)
    assert "nothing written" in lines[-1]
    assert not out.exists()


def test_toml_nan_is_a_problem_not_a_crash(tmp_path: Path) -> None:
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC.read_text().replace("dt = 0.1", "dt = nan"))
    r = _synth(spec, tmp_path / "o.json")
    assert r.returncode == 2 and "model.dt: must be finite" in r.stderr and "Traceback" not in r.stderr


def test_unreadable_spec_is_one_line(tmp_path: Path) -> None:
    spec = tmp_path / "s.toml"
    spec.write_text("name = [unclosed")
    r = _synth(spec, tmp_path / "o.json")
    assert r.returncode == 2 and "invalid TOML" in r.stderr and len(r.stderr.strip().splitlines()) == 1


# ---------------------------------------------------------------------------- (II.7) geometry


def test_box_difference_covers_the_closure() -> None:
    b = Box(np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    s = Box(np.array([0.0, -0.5]), np.array([2.0, 0.5]))
    pieces = box_difference(b, s)
    rng = np.random.default_rng(1)
    for x in rng.uniform(-1, 1, size=(500, 2)):
        outside = not s.contains(x)
        assert outside <= any(p.contains(x) for p in pieces)
        assert not any(p.contains(x) and s.contains(x, -1e-9) for p in pieces)  # none in the interior of s


def test_secret_cover_distance_exact_on_the_shipped_sets() -> None:
    spec = build_spec(BASE)
    worst, x = secret_cover_distance(spec.initial_set, spec.secret_set, spec.C)
    assert worst == pytest.approx(float(np.hypot(0.5, 0.3 - 0.05)), abs=1e-12)
    assert abs(x[0]) == 0.5 and abs(x[2]) == 0.3


def test_secret_cover_distance_with_several_pieces_matches_a_grid() -> None:
    """Two non-secret boxes either side: the worst start is equidistant from both (not a vertex)."""
    C = np.array([[1.0]])
    secret = Box(np.array([0.0]), np.array([1.0]))
    init = [Box(np.array([-1.0]), np.array([1.0])), Box(np.array([1.0]), np.array([2.0])),
            Box(np.array([-0.3]), np.array([0.0]))]
    worst, x = secret_cover_distance(init, secret, C, tol=1e-9)
    assert worst == pytest.approx(0.5, abs=1e-8) and x[0] == pytest.approx(0.5, abs=1e-6)
    # 2D, three pieces: compare against a dense grid (a lower bound) and its resolution
    C2 = np.eye(2)
    secret2 = Box(np.array([0.0, 0.0]), np.array([1.0, 1.0]))
    init2 = [secret2, Box(np.array([-0.2, 0.0]), np.array([0.0, 0.3])), Box(np.array([1.0, 0.9]), np.array([1.2, 1.0])),
             Box(np.array([0.4, -0.1]), np.array([0.5, 0.0]))]
    worst2, _ = secret_cover_distance(init2, secret2, C2, tol=1e-7)
    g = np.linspace(0, 1, 401)
    pts = np.array([[a, b] for a in g for b in g])
    pieces = [p for b in init2 for p in box_difference(b, secret2)]
    d = np.min([np.linalg.norm(pts - np.clip(pts, p.lower, p.upper), axis=1) for p in pieces], axis=0)
    assert float(np.max(d)) <= worst2 + 1e-9 <= float(np.max(d)) + 0.0025 * np.sqrt(2) + 1e-6


def test_general_output_matrix_uses_bounded_least_squares() -> None:
    C = np.array([[1.0, 1.0]])  # the intruder sees p_1 + p_2
    secret = Box(np.array([0.0, 0.0]), np.array([1.0, 1.0]))
    init = [Box(np.array([-1.0, 0.0]), np.array([1.0, 1.0]))]
    worst, _ = secret_cover_distance(init, secret, C)
    # secret outputs p_1 + p_2 in [0, 2], non-secret ones in [-1, 1]: the start (1, 1) is 1 away
    assert worst == pytest.approx(1.0, abs=1e-6)


def _leaves(obj: Any, path: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    if isinstance(obj, dict):
        return [path] + [p for k, v in obj.items() for p in _leaves(v, (*path, k))]
    if isinstance(obj, list):
        return [path] + [p for i, v in enumerate(obj) for p in _leaves(v, (*path, i))]
    return [path]


def test_check_spec_never_raises_on_any_mangled_value() -> None:
    """Fail closed: every key replaced by every kind of wrong value gives problems, never a crash."""
    junk: list[Any] = [None, "x", [], {}, -1, 0, float("inf"), float("nan"), True, [[1.0]], [1.0, "a"], {"lower": 1}]
    for path in _leaves(BASE):
        if not path:
            continue
        for value in junk:
            obj = copy.deepcopy(BASE)
            node: Any = obj
            for k in path[:-1]:
                node = node[k]
            node[path[-1]] = value
            problems = check_spec(obj)
            assert isinstance(problems, list)
            if not problems:
                build_spec(obj)  # whatever passes the check must build
    assert check_spec([]) == ["spec: top level must be an object"]  # type: ignore[arg-type]
