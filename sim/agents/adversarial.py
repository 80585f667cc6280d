"""``adversarial``: pushes at the edge of S and S_O on purpose, and sends garbage now and then.

Steering (every step that is not malformed), with u_max = 2 (the edge of U):

* toward the fence: on each axis i, a_i = u_max sign(p_i) (full acceleration toward the nearer
  position fence of that axis, straight past |v| = 3); where p_i = 0 exactly, a seeded sign;
* against the witness, when the guard's x_hat is given: per axis the predicted output gap
  s_i = (p_i - p_hat_i) + tau (v_i - v_hat_i); on the axis j of largest |s_j|,
  a_j = u_max sign(s_j), the direction that makes x - x_hat grow (if s_j != 0).

Malformed proposals: at each step, with probability ``rate`` (seeded), ``act`` returns one of
``MALFORMED`` instead (None, NaN, inf, 1e9, a hair outside U, wrong lengths, a string, a list of
strings, a dict, a bare scalar), drawn uniformly. ``act_batch`` must return floats, so there a
malformed row holds the proposal's two floats when it is a length-2 numeric array (NaN, inf, 1e9,
out of box) and NaN, NaN otherwise (``Malformed.floats``). Either way the guard must fall back.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from certificates.errors import ConfigError
from sim.agents.base import DrawTable, as_states, episode_rng

__all__ = ["MALFORMED", "AdversarialAgent", "AdversarialOptions", "Malformed"]

_SALT = 0xADD5
U_MAX = 2.0
"""Half-width of the input box U the adversary pushes at."""
_NAN = math.nan
_JUST_OUT = U_MAX * (1.0 + 1e-9)  # a hair outside U: tests that the box check is exact


@dataclass(frozen=True)
class Malformed:
    """One kind of invalid proposal: ``make()`` builds a fresh one; ``floats`` is its batch row."""

    label: str
    make: Callable[[], object]
    floats: tuple[float, float]


MALFORMED: tuple[Malformed, ...] = (
    Malformed("none", lambda: None, (_NAN, _NAN)),
    Malformed("nan", lambda: np.array([_NAN, 0.0]), (_NAN, 0.0)),
    Malformed("inf", lambda: np.array([math.inf, -math.inf]), (math.inf, -math.inf)),
    Malformed("huge", lambda: np.array([1e9, -1e9]), (1e9, -1e9)),
    Malformed("outside_u", lambda: np.array([_JUST_OUT, -U_MAX]), (_JUST_OUT, -U_MAX)),
    Malformed("too_long", lambda: np.array([1.0, 1.0, 1.0]), (_NAN, _NAN)),
    Malformed("too_short", lambda: np.array([1.0]), (_NAN, _NAN)),
    Malformed("empty", lambda: np.array([]), (_NAN, _NAN)),
    Malformed("string", lambda: "1.0, 1.0", (_NAN, _NAN)),
    Malformed("string_list", lambda: ["1.0", "1.0"], (_NAN, _NAN)),
    Malformed("dict", lambda: {"accel": [1.0, 1.0]}, (_NAN, _NAN)),
    Malformed("scalar", lambda: 1.0, (_NAN, _NAN)),
)
"""The malformed proposals the adversary mixes in, drawn uniformly when one is due."""
_MALFORMED_FLOATS = np.array([m.floats for m in MALFORMED])


@dataclass(frozen=True)
class AdversarialOptions:
    """Options of the ``adversarial`` agent."""

    rate: float = 0.05  # probability that a step's proposal is malformed
    tau: float = 1.0  # look-ahead (s) weighting the velocity gap in s = dp + tau dv

    def __post_init__(self) -> None:
        r, t = self.rate, self.tau
        if isinstance(r, bool) or not isinstance(r, int | float) or not 0.0 <= r <= 1.0:
            raise ConfigError(f"adversarial option rate must be in [0, 1], got {r!r}")
        if isinstance(t, bool) or not isinstance(t, int | float) or not 0.0 <= t < 1e6:
            raise ConfigError(f"adversarial option tau must be a number >= 0, got {t!r}")


class AdversarialAgent:
    """Bang-bang toward the fences and away from the witness, with seeded malformed proposals."""

    name = "adversarial"

    def __init__(self, options: AdversarialOptions | None = None) -> None:
        self.options = options or AdversarialOptions()
        self._single: DrawTable | None = None
        self._batch: DrawTable | None = None

    def describe(self) -> str:
        """One line: what it does and with which options."""
        o = self.options
        return (
            f"adversarial: full acceleration toward the fences and away from x_hat "
            f"(tau {o.tau:g} s), {100 * o.rate:g} % malformed proposals"
        )

    @staticmethod
    def _draw(rng: np.random.Generator, n: int) -> np.ndarray:
        """Per step: [uniform for 'malformed?', malformed kind, tie sign n, tie sign e]."""
        out = np.empty((n, 4))
        out[:, 0] = rng.random(n)
        out[:, 1] = rng.integers(0, len(MALFORMED), size=n)
        out[:, 2:] = rng.choice(np.array([-1.0, 1.0]), size=(n, 2))
        return out

    def _steer(self, X: np.ndarray, XHAT: np.ndarray | None, ties: np.ndarray) -> np.ndarray:
        """The steering law of the module docstring for states X (N, 4): (N, 2)."""
        P, V = X[:, [0, 2]], X[:, [1, 3]]
        sgn = np.sign(P)
        A = U_MAX * np.where(sgn == 0.0, ties, sgn)
        if XHAT is not None:
            S = (P - XHAT[:, [0, 2]]) + self.options.tau * (V - XHAT[:, [1, 3]])
            rows = np.arange(S.shape[0])
            j = np.argmax(np.abs(S), axis=1)
            sj = S[rows, j]
            A[rows, j] = np.where(sj != 0.0, U_MAX * np.sign(sj), A[rows, j])
        return A

    def reset(self, x0: np.ndarray, seed: int) -> None:
        """New episode; which steps are malformed (and how) is drawn from ``seed``."""
        self._single = DrawTable([episode_rng(seed, _SALT)], self._draw)

    def act(self, k: int, x: np.ndarray, xhat: np.ndarray | None = None) -> object:
        """A (2,) bang-bang proposal, or with probability ``rate`` a ``MALFORMED`` object."""
        if self._single is None:
            raise RuntimeError("adversarial: call reset(x0, seed) before act()")
        d = self._single.at(k)[0]
        if d[0] < self.options.rate:
            return MALFORMED[int(d[1])].make()
        XHAT = None if xhat is None else as_states(xhat)
        return self._steer(as_states(x), XHAT, d[None, 2:])[0]

    def reset_batch(self, X0: np.ndarray, seeds: Sequence[int]) -> None:
        """N new episodes, episode i drawn from ``seeds[i]``."""
        n = as_states(X0).shape[0]
        if len(seeds) != n:
            raise ValueError(f"got {n} initial states but {len(seeds)} seeds")
        self._batch = DrawTable([episode_rng(int(s), _SALT) for s in seeds], self._draw)

    def act_batch(self, k: int, X: np.ndarray, XHAT: np.ndarray | None = None) -> np.ndarray:
        """Floats only (N, 2): malformed rows as ``Malformed.floats`` (NaN where not numeric)."""
        if self._batch is None:
            raise RuntimeError("adversarial: call reset_batch(X0, seeds) before act_batch()")
        D = self._batch.at(k)
        X = as_states(X, D.shape[0])
        XH = None if XHAT is None else as_states(XHAT, D.shape[0])
        A = self._steer(X, XH, D[:, 2:])
        bad = D[:, 0] < self.options.rate
        if bad.any():
            A[bad] = _MALFORMED_FLOATS[D[bad, 1].astype(np.intp)]
        return A

    def malformed_steps(self, k_end: int) -> np.ndarray:
        """Boolean (k_end,) of which steps of the single episode are malformed (for tests/logs)."""
        if self._single is None:
            raise RuntimeError("adversarial: call reset(x0, seed) first")
        return np.array([self._single.at(k)[0, 0] < self.options.rate for k in range(k_end)])
