"""``tracker``: a neural-network setpoint provider that chases changing targets too fast.

This is the stand-in for the paper's DDPG agent (Section IV): an MLP (``mlp.py``, weights shipped in
``data/tracker.npz``, trained by ``python -m sim.agents.train_tracker``) that flies a quadrotor
toward a series of targets, a new one every ``period_min``..``period_max`` steps, each axis drawn
uniformly from [-target_range, target_range] (so about half the targets lie outside the safe box
|p| <= 100). It cruises at about 6 m/s where it can: left alone it leaves |v| <= 3 within about
1.5 s and often |p| <= 100.

Network input (per axis, scaled by ``feature_scale``): the target minus the position, and the
velocity, i.e. f = [(t_n - p_n)/50, v_n/5, (t_e - p_e)/50, v_e/5]. Output: u = 2 tanh(.) per axis,
so every proposal is a valid input in U = [-2, 2]^2 (the guard judges its safety, not its validity).

It imitates the expert tracking law (per axis, saturations sat_c(s) = clip(s, -c, c))

    v_des = sat_vmax(k (t - p)),   a = sat_amax(kp (v_des - v))

with ``ExpertGains`` (vmax 6 m/s, k 0.25 1/s, kp 6 1/s, amax 2 m/s^2).

In 3D (states [p_n, v_n, p_e, v_e, p_d, v_d]) the network flies the horizontal plane exactly as
in 2D, and the vertical axis chases its own target altitude offset, drawn per target segment from
a separate stream (uniform in [-vertical_range, vertical_range], default 12 m: beyond an altitude
band of +-8 m), with the same expert law and ``VERTICAL_GAINS`` (3 m/s climb and sink, twice
a 1.5 m/s limit). The proposals are scaled to the input box U given (``input_box``; default
[-2, 2] per axis, then the scaling is exactly 1): the network's 2 tanh(.) maps onto [lo, hi] per
axis, so every proposal is a valid input.

Inference is ``FixedPointMLP``: exact integer arithmetic in float64, so ``act`` and ``act_batch``
agree bit for bit. The current target is folded into the first layer's integer offset when the
target changes, so ``act`` costs one quantization and three small matrix products.
"""

from __future__ import annotations

import bisect
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from certificates.errors import ConfigError
from sim.agents.base import InputBox, as_states, axes_of, episode_rng, input_box
from sim.agents.mlp import FixedPointMLP, MLPParams, load_params

__all__ = [
    "VERTICAL_GAINS",
    "ExpertGains",
    "TargetSchedule",
    "TrackerAgent",
    "TrackerOptions",
    "TrackerWeights",
    "expert_accel",
    "features",
    "load_tracker_weights",
    "shipped_weights_path",
]

_SALT = 0x7A11  # tracker's stream of episode randomness (see base.episode_rng)
_SALT_D = 0x7A12  # the vertical targets' stream (3D), apart so the horizontal ones equal 2D's
FEATURE_MAX = 16.0
"""Each quantized feature (-p/50, v/5) is clipped to +-FEATURE_MAX (|p| 800 m, |v| 80 m/s)."""


@dataclass(frozen=True)
class ExpertGains:
    """Gains of the expert tracking law the network imitates."""

    vmax: float = 6.0  # cruise speed, m/s (above the safe 3 m/s on purpose)
    k: float = 0.25  # position gain, 1/s: slows down within vmax/k = 24 m of the target
    kp: float = 6.0  # velocity gain, 1/s
    amax: float = 2.0  # acceleration bound, m/s^2 (the input box U)

    def as_array(self) -> np.ndarray:
        """[vmax, k, kp, amax]."""
        return np.array([self.vmax, self.k, self.kp, self.amax])


def expert_accel(E: np.ndarray, V: np.ndarray, gains: ExpertGains = ExpertGains()) -> np.ndarray:
    """The expert's acceleration, elementwise per axis, for target minus position E, velocity V."""
    v_des = np.clip(gains.k * np.asarray(E), -gains.vmax, gains.vmax)
    return np.clip(gains.kp * (v_des - np.asarray(V)), -gains.amax, gains.amax)


def features(X: np.ndarray, T: np.ndarray, feature_scale: np.ndarray) -> np.ndarray:
    """Float network features of states X (N, 4) with targets T (N, 2): [(t-p)/s0, v/s1, ...]."""
    E = np.asarray(T) - np.asarray(X)[:, [0, 2]]
    F = np.empty((E.shape[0], 4))
    F[:, [0, 2]] = E
    F[:, [1, 3]] = np.asarray(X)[:, [1, 3]]
    return F / feature_scale


@dataclass(frozen=True)
class TrackerOptions:
    """Options of the ``tracker`` agent (validated; a bad value raises ConfigError)."""

    weights: str | None = None  # path of an .npz written by train_tracker; None: the shipped one
    period_min: int = 100  # a new target every period_min..period_max steps (inclusive)
    period_max: int = 150
    target_range: float = 150.0  # each target coordinate is uniform in [-range, range], metres
    vertical_range: float = 12.0  # 3D: each vertical target offset is uniform in [-range, range], metres

    def __post_init__(self) -> None:
        for name in ("period_min", "period_max"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"tracker option {name} must be an int >= 1, got {value!r}")
        if self.period_max < self.period_min:
            raise ConfigError("tracker option period_max must be >= period_min")
        r = self.target_range
        if isinstance(r, bool) or not isinstance(r, int | float) or not 0.0 <= r <= 400.0:
            raise ConfigError(f"tracker option target_range must be in [0, 400] m, got {r!r}")
        r = self.vertical_range
        if isinstance(r, bool) or not isinstance(r, int | float) or not 0.0 <= r <= 400.0:
            raise ConfigError(f"tracker option vertical_range must be in [0, 400] m, got {r!r}")


VERTICAL_GAINS = ExpertGains(vmax=3.0, k=0.25, kp=6.0, amax=2.0)
"""The vertical chaser's gains (3D): 3 m/s climb/sink; it saturates at U's vertical bounds, not amax."""


@dataclass(frozen=True)
class TrackerWeights:
    """A trained tracker network and how to feed it."""

    params: MLPParams
    feature_scale: np.ndarray  # (4,): [position, velocity, position, velocity] scales
    gains: ExpertGains  # the expert it imitates
    meta: dict[str, Any] = field(default_factory=dict)  # training config and measured figures


def shipped_weights_path() -> Path:
    """Path of the shipped weights, ``sim/agents/data/tracker.npz``."""
    return Path(str(resources.files("sim.agents").joinpath("data", "tracker.npz")))


def load_tracker_weights(path: str | Path | None = None) -> TrackerWeights:
    """Load tracker weights (default: the shipped file). ConfigError on a missing or bad file."""
    file = shipped_weights_path() if path is None else Path(path)
    try:
        params, extra = load_params(file)
        feature_scale = np.asarray(extra["feature_scale"], dtype=np.float64)
        gains = ExpertGains(*(float(g) for g in extra["gains"]))
        meta = json.loads(str(extra["meta"])) if "meta" in extra else {}
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ConfigError(f"cannot load tracker weights {file}: {err}") from err
    if params.sizes[0] != 4 or params.sizes[-1] != 2 or feature_scale.shape != (4,):
        raise ConfigError(f"tracker weights {file}: expected 4 inputs and 2 outputs")
    if not np.all(feature_scale > 0):
        raise ConfigError(f"tracker weights {file}: feature_scale must be positive")
    return TrackerWeights(params, feature_scale, gains, meta)


class TargetSchedule:
    """The targets of one episode: target j holds from step starts[j] to starts[j+1] - 1.

    Drawn from the episode generator in chunks of ``CHUNK`` targets, in order (period then
    target), so the schedule is a pure function of (seed, options).
    """

    CHUNK = 16

    def __init__(self, seed: int, options: TrackerOptions, axes: int = 2) -> None:
        self._rng = episode_rng(seed, _SALT)
        self._rng_d = episode_rng(seed, _SALT_D) if axes > 2 else None
        self._options = options
        self.starts: list[int] = []
        self.targets: list[np.ndarray] = []  # (2,) horizontal, or (3,) with the vertical offset
        self.blocks: list[tuple[np.ndarray, np.ndarray]] = []  # each draw's (periods, targets), in order
        self._end = 0  # first step not covered yet

    def _extend(self) -> None:
        o = self._options
        periods = self._rng.integers(o.period_min, o.period_max + 1, size=self.CHUNK)
        targets = self._rng.uniform(-o.target_range, o.target_range, size=(self.CHUNK, 2))
        if self._rng_d is not None:
            down = self._rng_d.uniform(-o.vertical_range, o.vertical_range, size=(self.CHUNK, 1))
            targets = np.concatenate([targets, down], axis=1)
        ends = self._end + np.cumsum(periods)
        self.starts.append(self._end)
        self.starts.extend(ends[:-1].tolist())
        self.targets.extend(targets)  # its rows
        self.blocks.append((periods, targets))
        self._end = int(ends[-1])

    def segment(self, k: int) -> tuple[int, int, np.ndarray]:
        """(first step, one past the last step, target) of the target active at step ``k``."""
        if k < 0:
            raise ValueError(f"step index must be >= 0, got {k}")
        while k >= self._end:
            self._extend()
        j = bisect.bisect_right(self.starts, k) - 1
        end = self.starts[j + 1] if j + 1 < len(self.starts) else self._end
        return self.starts[j], end, self.targets[j]


class TrackerAgent:
    """MLP target tracker (the paper's DDPG stand-in); see the module docstring."""

    name = "tracker"

    def __init__(
        self,
        options: TrackerOptions | None = None,
        weights: TrackerWeights | None = None,
        input_box: InputBox | None = None,
    ) -> None:
        self.options = options or TrackerOptions()
        self._box_given = input_box
        self._axes = 2
        self._scaled = False  # network output 2 tanh(.) mapped onto a box other than [-2, 2]^2
        self._scale_hi = self._scale_lo = np.ones(2)
        self._v_lo, self._v_hi = -2.0, 2.0
        if weights is None:
            weights = load_tracker_weights(self.options.weights)
        self.weights = weights
        self._net = FixedPointMLP(weights.params)
        unit = self._net.act_unit
        fs = weights.feature_scale
        # quantized input q = rint(clip(x * s)): [-p_n, v_n, -p_e, v_e] scaled; the target part of
        # (t - p) goes into the first layer's integer offset (see _offset).
        self._s = np.array([-unit / fs[0], unit / fs[1], -unit / fs[2], unit / fs[3]])
        self._t_s = np.array([unit / fs[0], unit / fs[2]])
        self._qmax = FEATURE_MAX * unit
        q_target = self.options.target_range * self._t_s
        self._net.check_exact(
            np.array([self._qmax + q_target[0], self._qmax, self._qmax + q_target[1], self._qmax])
        )
        W0 = self._net.W[0]
        self._w_tn, self._w_te, self._b0 = W0[0], W0[2], self._net.b[0]
        # single episode
        self._schedule: TargetSchedule | None = None
        self._start = self._end = 0
        self._c = self._b0
        # batch
        self._schedules: list[TargetSchedule] = []
        self._starts = self._ends = np.zeros(0, dtype=np.int64)
        self._C = np.zeros((0, self._b0.shape[0]))
        self._Ct = self._C.copy()
        self._T = np.zeros((0, 2))
        self._TD = np.zeros(0)  # 3D: the batch's vertical targets

    def _use_axes(self, axes: int) -> None:
        """Scale the proposals to the input box for states of ``axes`` axes (2 or 3)."""
        if axes not in (2, 3):
            raise ConfigError(f"tracker: flies 2 or 3 axes (north, east[, down]), got states with {axes}")
        try:
            lo, hi = input_box(self._box_given, axes)
        except ValueError as err:
            raise ConfigError(f"tracker: {err}") from err
        self._axes = axes
        amax = self.weights.gains.amax
        self._scale_hi, self._scale_lo = hi[:2] / amax, -lo[:2] / amax
        self._scaled = not (np.all(hi[:2] == amax) and np.all(lo[:2] == -amax))
        if axes == 3:
            self._v_lo, self._v_hi = float(lo[2]), float(hi[2])

    def _out(self, U: np.ndarray, X: np.ndarray, TD: np.ndarray | None) -> np.ndarray:
        """The network's horizontal proposals U (M, 2) mapped onto U; in 3D the vertical one added."""
        if self._scaled:
            U = np.where(U > 0.0, U * self._scale_hi, U * self._scale_lo)
        if TD is None:
            return U
        # vertical: the expert law, saturated to [lo_d, hi_d] instead of +-amax
        g = VERTICAL_GAINS
        v_des = np.clip(g.k * (TD - X[:, 4]), -g.vmax, g.vmax)
        a = np.clip(g.kp * (v_des - X[:, 5]), self._v_lo, self._v_hi)
        return np.concatenate([U, a[:, None]], axis=1)

    def describe(self) -> str:
        """One line: what it does and with which options."""
        o, g = self.options, self.weights.gains
        sizes = "-".join(str(s) for s in self.weights.params.sizes)
        return (
            f"tracker: MLP {sizes} (tanh) imitating a {g.vmax:g} m/s target chaser; new target "
            f"every {o.period_min}-{o.period_max} steps, |target| <= {o.target_range:g} m per axis"
        )

    def _offset(self, target: np.ndarray) -> np.ndarray:
        """First-layer integer offset(s) for target(s) (2,) or (M, 2): their part of (t - p) W_0
        plus the bias. Integers, so exact (the same whether computed alone or in a batch)."""
        qt = np.rint(np.asarray(target, dtype=np.float64) * self._t_s)
        return qt[..., 0:1] * self._w_tn + qt[..., 1:2] * self._w_te + self._b0

    def policy(self, X: np.ndarray, T: np.ndarray) -> np.ndarray:
        """The network's proposals (M, 2) for states X (M, 4) chasing targets T (M, 2).

        Stateless (no schedule); equal to what ``act`` returns for that state and target.
        """
        X = as_states(X, dim=4)
        Q = np.rint(np.minimum(np.maximum(np.multiply(X, self._s), -self._qmax), self._qmax))
        return self._net.forward(Q, self._offset(np.asarray(T, dtype=np.float64).reshape(-1, 2)))

    # -- one episode -------------------------------------------------------------------------
    def reset(self, x0: np.ndarray, seed: int) -> None:
        """New episode; its target schedule is drawn from ``seed`` (x0 fixes only the axes)."""
        self._use_axes(axes_of(x0))
        self._schedule = TargetSchedule(seed, self.options, self._axes)
        self._enter(0)

    def _enter(self, k: int) -> None:
        if self._schedule is None:
            raise RuntimeError("tracker: call reset(x0, seed) before act()")
        self._start, self._end, target = self._schedule.segment(k)
        self._target = target
        self._c = self._offset(target[:2])

    def target_at(self, k: int) -> np.ndarray:
        """The target (p_n, p_e[, p_d]) the single episode chases at step ``k``."""
        if self._schedule is None:
            raise RuntimeError("tracker: call reset(x0, seed) first")
        return self._schedule.segment(k)[2].copy()

    def act(self, k: int, x: np.ndarray, xhat: np.ndarray | None = None) -> np.ndarray:
        """Acceleration proposal (m,) in U for state ``x`` (2m,) at step ``k``; xhat is ignored."""
        if not self._start <= k < self._end:
            self._enter(k)
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (2 * self._axes,):
            raise ValueError(f"tracker: state must have {2 * self._axes} numbers, got shape {x.shape}")
        q = np.rint(np.minimum(np.maximum(np.multiply(x[:4], self._s), -self._qmax), self._qmax))
        u = self._net.forward(q, self._c)
        if self._axes == 2 and not self._scaled:
            return u
        td = None if self._axes == 2 else np.array([self._target[2]])
        return self._out(u[None, :], x[None, :], td)[0]

    # -- N episodes --------------------------------------------------------------------------
    def reset_batch(self, X0: np.ndarray, seeds: Sequence[int]) -> None:
        """N new episodes, episode i with seed ``seeds[i]`` (X0 only fixes N)."""
        n = as_states(X0).shape[0]
        if len(seeds) != n:
            raise ValueError(f"got {n} initial states but {len(seeds)} seeds")
        self._use_axes(axes_of(X0))
        self._schedules = [TargetSchedule(int(s), self.options, self._axes) for s in seeds]
        self._starts = np.zeros(n, dtype=np.int64)
        self._ends = np.zeros(n, dtype=np.int64)  # empty segments: refreshed at the first step
        self._C = np.zeros((n, self._b0.shape[0]))
        self._Ct = self._net.offset_table(self._C)  # _C in the units of the network's batch activation (kept with _C)
        self._T = np.zeros((n, 2))
        self._TD = np.zeros(n)
        # Every run's first drawn segments as arrays (the same draws the schedule makes on its first
        # use), so a run entering its next segment is refreshed over runs at once; a run that needs
        # anything else (a step before its segment, or past these) goes through its schedule.
        for sch in self._schedules:
            sch.segment(0)
        # segment(0) made each schedule's first draw and only that (every period is >= 1): stacked,
        # its segments start at 0 and at the periods' sums
        S = TargetSchedule.CHUNK if n else 0
        self._seg = np.zeros((n, S + 1), dtype=np.int64)
        self._seg_t = np.zeros((n, S, 3 if self._axes == 3 else 2))
        if n:
            np.cumsum(np.stack([sch.blocks[0][0] for sch in self._schedules]), axis=1, out=self._seg[:, 1:])
            self._seg_t = np.stack([sch.blocks[0][1] for sch in self._schedules])
        self._ptr = np.full(n, -1, dtype=np.int64)  # the segment of _seg each run is in (-1: none yet)
        # Stepping on one step at a time within the drawn segments, a step only enters the runs whose
        # next segment starts there: their offsets are computed ahead for a window of steps at once
        # (_window), and _ptr, _starts, _ends and _T are brought up to date only when needed (_sync).
        self._last = -1  # the step the batch's offsets are for (-1: none yet)
        self._lazy = False  # _ptr, _starts, _ends, _T not yet brought to _last
        self._drawn_end = int(self._seg[:, S].min()) if n else 0  # every run's drawn segments reach this step
        self._win_lo = self._win_hi = 0
        self._win_ptr = np.zeros(1, dtype=np.int64)
        self._win_rows = np.zeros(0, dtype=np.int64)
        self._win_C = self._win_Ct = np.zeros((0, self._b0.shape[0]))
        self._win_TD = np.zeros(0)

    WINDOW = 128
    """Steps whose segment entries :meth:`_window` computes at once."""

    def _window(self, k: int) -> None:
        """The entries into a drawn segment at steps k .. k + WINDOW - 1 (within the drawn segments),
        in step order: their rows, offsets (each row's own ``_offset``, elementwise) and targets."""
        hi = min(k + self.WINDOW, self._drawn_end)
        S = self._seg_t.shape[1]
        st = self._seg[:, 1:S]  # the starts of every run's drawn segments after its first
        r, j = np.nonzero((st >= k) & (st < hi))
        j += 1
        steps = self._seg[r, j]
        order = np.argsort(steps, kind="stable")
        r, j, steps = r[order], j[order], steps[order]
        tg = self._seg_t[r, j]
        self._win_rows = r
        self._win_ptr = np.searchsorted(steps, np.arange(k, hi + 1))
        self._win_C = self._offset(tg[:, :2])
        self._win_Ct = self._net.offset_table(self._win_C)
        self._win_TD = tg[:, 2] if tg.shape[1] > 2 else np.zeros(0)
        self._win_lo, self._win_hi = k, hi

    def _sync(self) -> None:
        """_ptr, _starts, _ends, _T and _TD of every run at step _last (each within its drawn segments)."""
        if not self._lazy:
            return
        S = self._seg_t.shape[1]
        j = np.count_nonzero(self._seg[:, :S] <= self._last, axis=1) - 1
        rows = np.arange(j.shape[0])
        self._ptr[:] = j
        self._starts[:] = self._seg[rows, j]
        self._ends[:] = self._seg[rows, j + 1]
        tg = self._seg_t[rows, j]
        self._T[:] = tg[:, :2]
        if tg.shape[1] > 2:
            self._TD[:] = tg[:, 2]
        self._lazy = False

    def _refresh(self, k: int) -> None:
        if k == self._last:
            return
        if k == self._last + 1 and 0 < k < self._drawn_end:
            # the next step within the drawn segments: only the runs entering a segment now change
            if not self._win_lo <= k < self._win_hi:
                self._window(k)
            a, b = int(self._win_ptr[k - self._win_lo]), int(self._win_ptr[k - self._win_lo + 1])
            if b > a:
                rows = self._win_rows[a:b]
                self._C[rows] = self._win_C[a:b]
                self._Ct[rows] = self._win_Ct[a:b]
                if self._win_TD.size:
                    self._TD[rows] = self._win_TD[a:b]
            self._last = k
            self._lazy = True
            return
        self._sync()
        self._last = k
        stale = np.flatnonzero((k < self._starts) | (k >= self._ends))
        if not stale.size:
            return
        S = self._seg_t.shape[1]
        j = self._ptr[stale] + 1
        nxt = (j >= 0) & (j < S)
        jc = np.minimum(np.maximum(j, 0), max(S - 1, 0))
        if S:
            nxt &= (self._seg[stale, jc] <= k) & (k < self._seg[stale, jc + 1])
        vec = stale[nxt]
        if vec.size:
            jv = j[nxt]
            self._ptr[vec] = jv
            self._starts[vec] = self._seg[vec, jv]
            self._ends[vec] = self._seg[vec, jv + 1]
            tg = self._seg_t[vec, jv]
            self._T[vec] = tg[:, :2]
            if tg.shape[1] > 2:
                self._TD[vec] = tg[:, 2]
            self._C[vec] = self._offset(tg[:, :2])  # elementwise: each row as _offset of its own target
            self._Ct[vec] = self._net.offset_table(self._C[vec])
        rest = stale[~nxt]
        if rest.size:
            self._ptr[rest] = S  # from now on through the schedule
        for i in rest:
            start, end, target = self._schedules[i].segment(k)
            self._starts[i], self._ends[i] = start, end
            self._T[i] = target[:2]
            if target.shape[0] > 2:
                self._TD[i] = target[2]
            self._C[i] = self._offset(target[:2])
            self._Ct[i] = self._net.offset_table(self._C[i])

    def targets_at(self, k: int) -> np.ndarray:
        """Targets (N, 2) of the batch episodes at step ``k`` ((N, 3) in 3D, the vertical last)."""
        self._refresh(k)
        self._sync()
        if self._axes == 3:
            return np.concatenate([self._T, self._TD[:, None]], axis=1)
        return self._T.copy()

    def act_batch(self, k: int, X: np.ndarray, XHAT: np.ndarray | None = None) -> np.ndarray:
        """Proposals (N, m) for states X (N, 2m); row i equals ``act`` of episode i exactly."""
        if k < 0:
            raise ValueError(f"step index must be >= 0, got {k}")
        X = as_states(X, len(self._schedules), dim=2 * self._axes)
        self._refresh(k)
        Q = np.rint(np.minimum(np.maximum(np.multiply(X[:, :4], self._s), -self._qmax), self._qmax))
        U = self._net.forward(Q, self._C, self._Ct, within_checked=True)  # Q clipped, targets in range
        if self._axes == 2 and not self._scaled:
            return U
        return self._out(U, X, self._TD if self._axes == 3 else None)
