"""A small tanh multilayer perceptron in plain numpy: training (backprop, Adam) and exact inference.

Network (L layers, hidden activation tanh, bounded output):

    h_0 = f,   h_l = tanh(h_{l-1} W_l + b_l)  (l < L),   y = out_scale * tanh(h_{L-1} W_L + b_L)

``forward``/``forward_train``/``backward`` are the float64 training path. ``FixedPointMLP`` is the
inference path the agents use. It evaluates the same network in fixed point embedded in float64:
inputs and hidden activations are rounded to multiples of 2^-ACT_BITS and weights to multiples of
2^-WEIGHT_BITS, so every pre-activation is an integer (in units of 2^-(ACT_BITS+WEIGHT_BITS)) far
below 2^53. Sums of such integers are exact in any order, so the result of a matrix product does
not depend on how BLAS blocks it: one row evaluated alone (``act``) gives bit for bit the same
output as that row inside a batch of N (``act_batch``), on any BLAS build. The rounding changes the
output by about 1e-3 at most (measured by ``train_tracker``); ``check_exact`` proves the 2^53
bound for a given input bound.

A batch's hidden activations rint(2^ACT_BITS tanh(.)) come either from ``np.tanh`` itself or from
:class:`QuantTanh`'s table, whichever is faster on this machine (:func:`batch_activation`,
measured once per process): the same integers either way, so the choice changes only the time.
numpy's float64 ``tanh`` is a SIMD loop on most x86 builds of numpy 2 (about 1 ns an element) and
a scalar libm call per element on others (about 30 ns), where the table is about 3x cheaper.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np

__all__ = [
    "ACT_BITS",
    "BATCH_ACTIVATIONS",
    "WEIGHT_BITS",
    "Adam",
    "FixedPointMLP",
    "MLPParams",
    "QuantTanh",
    "backward",
    "batch_activation",
    "forward",
    "forward_train",
    "init_params",
    "load_params",
    "save_params",
]

ACT_BITS = 18
"""Inputs and hidden activations are multiples of 2^-ACT_BITS in ``FixedPointMLP``."""
WEIGHT_BITS = 20
"""Weights are multiples of 2^-WEIGHT_BITS (biases of 2^-(ACT_BITS+WEIGHT_BITS))."""
_EXACT_LIMIT = 2.0**52  # keep every partial sum strictly inside float64's exact integer range


@dataclass(frozen=True)
class MLPParams:
    """Weights ``W_l`` (n_{l-1}, n_l) and biases ``b_l`` (n_l,) of each layer, and ``out_scale``."""

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    out_scale: float

    def __post_init__(self) -> None:
        if len(self.weights) != len(self.biases) or not self.weights:
            raise ValueError("an MLP needs as many bias vectors as weight matrices, at least one")
        for i, (W, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if W.ndim != 2 or b.shape != (W.shape[1],):
                raise ValueError(f"layer {i}: weight {W.shape} and bias {b.shape} do not match")
            if i and W.shape[0] != self.weights[i - 1].shape[1]:
                raise ValueError(f"layer {i}: input size {W.shape[0]} != previous output size")
            if not (np.all(np.isfinite(W)) and np.all(np.isfinite(b))):
                raise ValueError(f"layer {i}: non-finite weights")

    @property
    def sizes(self) -> tuple[int, ...]:
        """Layer widths, input first: e.g. (4, 64, 64, 2)."""
        return (self.weights[0].shape[0], *(W.shape[1] for W in self.weights))

    def arrays(self) -> list[np.ndarray]:
        """All parameters as a flat list [W_1, b_1, W_2, b_2, ...] (copies)."""
        out: list[np.ndarray] = []
        for W, b in zip(self.weights, self.biases, strict=True):
            out += [W.copy(), b.copy()]
        return out

    @classmethod
    def from_arrays(cls, arrays: list[np.ndarray], out_scale: float) -> MLPParams:
        """Inverse of ``arrays``."""
        return cls(tuple(arrays[0::2]), tuple(arrays[1::2]), out_scale)


def init_params(sizes: tuple[int, ...], out_scale: float, rng: np.random.Generator) -> MLPParams:
    """Glorot-uniform weights and zero biases for layer widths ``sizes``."""
    weights, biases = [], []
    for n_in, n_out in itertools.pairwise(sizes):
        lim = np.sqrt(6.0 / (n_in + n_out))
        weights.append(rng.uniform(-lim, lim, size=(n_in, n_out)))
        biases.append(np.zeros(n_out))
    return MLPParams(tuple(weights), tuple(biases), out_scale)


def forward(params: MLPParams, F: np.ndarray) -> np.ndarray:
    """Float64 forward pass of a batch of features ``F`` (N, n_in) -> (N, n_out)."""
    h = F
    for W, b in zip(params.weights[:-1], params.biases[:-1], strict=True):
        h = np.tanh(h @ W + b)
    return params.out_scale * np.tanh(h @ params.weights[-1] + params.biases[-1])


def forward_train(params: MLPParams, F: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """Forward pass keeping what ``backward`` needs: (output, [h_0, ..., h_{L-1}, tanh(z_L)])."""
    cache = [F]
    h = F
    for W, b in zip(params.weights[:-1], params.biases[:-1], strict=True):
        h = np.tanh(h @ W + b)
        cache.append(h)
    t = np.tanh(h @ params.weights[-1] + params.biases[-1])
    cache.append(t)
    return params.out_scale * t, cache


def backward(params: MLPParams, cache: list[np.ndarray], dY: np.ndarray) -> list[np.ndarray]:
    """Gradients [dW_1, db_1, ...] of a loss with output gradient ``dY`` (N, n_out)."""
    L = len(params.weights)
    grads: list[np.ndarray] = [np.empty(0)] * (2 * L)
    dz = dY * params.out_scale * (1.0 - cache[-1] ** 2)
    for layer in range(L - 1, -1, -1):
        h_in = cache[layer]
        grads[2 * layer] = h_in.T @ dz
        grads[2 * layer + 1] = dz.sum(axis=0)
        if layer:
            dz = (dz @ params.weights[layer].T) * (1.0 - h_in**2)
    return grads


class Adam:
    """Adam (Kingma and Ba, 2015) over a list of arrays, updated in place."""

    def __init__(
        self,
        shapes: list[tuple[int, ...]],
        beta1: float = 0.9,
        beta2: float = 0.999,
        eps: float = 1e-8,
    ) -> None:
        self.m = [np.zeros(s) for s in shapes]
        self.v = [np.zeros(s) for s in shapes]
        self.beta1, self.beta2, self.eps = beta1, beta2, eps
        self.t = 0

    def step(self, arrays: list[np.ndarray], grads: list[np.ndarray], lr: float) -> None:
        """One Adam update of ``arrays`` (in place) with learning rate ``lr``."""
        self.t += 1
        c1 = 1.0 - self.beta1**self.t
        c2 = 1.0 - self.beta2**self.t
        for p, g, m, v in zip(arrays, grads, self.m, self.v, strict=True):
            m *= self.beta1
            m += (1.0 - self.beta1) * g
            v *= self.beta2
            v += (1.0 - self.beta2) * g * g
            p -= lr * (m / c1) / (np.sqrt(v / c2) + self.eps)


QTANH_MIN_SIZE = 2048
"""Hidden layers of at least this many numbers (a batch) go through :class:`QuantTanh` where the
table is the faster (:func:`batch_activation`); smaller ones (one state) always through ``np.tanh``
itself, which is cheaper there. Both give the same integers."""

BATCH_ACTIVATIONS = ("tanh", "table")
"""How a batch's hidden activations are computed: ``np.tanh`` itself, or :class:`QuantTanh`."""


BLOCK_VALUES = 32768
"""A batch whose widest layer holds more values than this is evaluated in (about equal) blocks of
rows, each within it: a layer of 1000 runs x 64 (512 KB, its gather twice that) spills the core's
L2 cache and costs about twice as much per value as two blocks of 500 runs (measured on a 2-core
EPYC VM with 512 KB L2 per core)."""


class QuantTanh:
    """``rint(tanh(z 2^-(ACT_BITS+WEIGHT_BITS)) 2^ACT_BITS)`` for an array of pre-activations z, the
    hidden activation of :class:`FixedPointMLP`, the same integers as computed with ``np.tanh``
    but about 3x cheaper on a batch where numpy's float64 tanh is a scalar libm call per element
    (where it is a SIMD loop, ``np.tanh`` is the cheaper: :func:`batch_activation` measures which).

    The value is the tangent at the nearest of the nodes x_j = j 2^-TABLE_BITS on [-8, 8], from a
    table of ``2^ACT_BITS np.tanh(x_j)`` and its derivative there, kept as the tangent's intercept
    and slope in table units, so a value is one gather, one product and one sum (the nearest node by
    the round-to-nearest of adding 1.5 2^52, read back as an integer). Within half a spacing of
    its node the tangent's error is at most (h/2)^2/2 max|tanh''| = h^2/8 max|tanh''| (h the node
    spacing, max|tanh''| = 4/(3 sqrt 3)) times 2^ACT_BITS, i.e. :attr:`bound` (6e-3 units), plus
    a few ulps of the table, of the sum (below 1e-8 units) and of ``np.tanh`` itself; the end
    nodes' slopes are 0 (their values hold beyond the table, within 3e-5 units of the tangent
    inside it). So where the interpolated value is farther
    than :data:`margin` from a half-integer, no half-integer lies between it and
    2^ACT_BITS np.tanh(x), and both round to the same integer; the few others (about 1.3 %) are
    computed with ``np.tanh`` as before. Beyond [-8, 8] the activation is +-2^ACT_BITS (the table's
    end values, 0.06 units from it, round there); a non-finite z gives what np.tanh gives (inf:
    +-2^ACT_BITS, NaN: NaN); a pre-activation of exactly -0 gives +0 (np.tanh: -0), equal as
    numbers. :attr:`ok` is False if a check against ``np.tanh`` on sample points at start-up
    fails (another libm): then ``np.tanh`` is used everywhere."""

    TABLE_BITS = 11

    def __init__(self) -> None:
        h = 2.0**-self.TABLE_BITS
        self._n = n = 8 * 2**self.TABLE_BITS  # nodes -8 .. 8: j = 0 .. 2n
        a = 2.0**ACT_BITS
        self._a = a
        self._zu = 2.0 ** -(ACT_BITS + WEIGHT_BITS)
        self._scale = self._zu * 2.0**self.TABLE_BITS  # z to table units (a power of two: exact)
        th = np.tanh((np.arange(2 * n + 1) - n) * h)
        v = th * a
        self._v = v
        d = a * h * (1.0 - th * th)  # the derivative at each node, per table unit
        d[0] = d[-1] = 0.0  # beyond the table: its end values
        self._d = d
        # the tangent at node j as intercept + slope s (s in table units), side by side in one
        # complex (exact: a complex holds two doubles), so a lookup is one gather
        self._cd = (v - d * np.arange(2 * n + 1, dtype=np.float64)) + 1j * d
        self.bound = h * h / 8.0 * (4.0 / (3.0 * np.sqrt(3.0))) * a
        self.margin = self.bound + 5e-4  # the ulps (about 1e-10 units) with room to spare
        self.ok = True
        rng = np.random.default_rng(0)
        z = np.rint(np.concatenate([rng.uniform(-9.0, 9.0, 1 << 16), rng.standard_cauchy(1 << 12) * 4.0,
                                    [0.0, -0.0, 8.0, -8.0, 7.99, -7.99]]) / self._zu)
        self.ok = bool(np.array_equal(self(z), self._exact(z)))

    def _exact(self, z: np.ndarray) -> np.ndarray:
        return np.rint(np.tanh(z * self._zu) * self._a)

    def table_units(self, z: np.ndarray) -> np.ndarray:
        """z in the table's units, shifted by its centre: z 2^(TABLE_BITS-ACT_BITS-WEIGHT_BITS) + 8 2^TABLE_BITS,
        exact for |z| < 2^52 (a power-of-two scaling and a sum of two multiples of 2^-26 below 2^27)."""
        t = z * self._scale
        t += float(self._n)
        return t

    def __call__(self, z: np.ndarray) -> np.ndarray:
        return self.from_table_units(self.table_units(z))

    def from_table_units(self, s: np.ndarray, bounded: bool = False) -> np.ndarray:
        """The activations for pre-activations given in table units (:meth:`table_units`); s may be
        overwritten. ``bounded``: every s is known finite with |s| < 2^50 (a hidden layer fed by
        activations, whose pre-activations are bounded by its weights): then the indices need no
        clipping first (beyond the table the gather's clip gives the end nodes, whose values
        round to +-2^ACT_BITS as the values there do)."""
        if not bounded:
            np.clip(s, 0.0, float(2 * self._n), out=s)  # NaN stays NaN: decided by np.tanh below
        # the nearest node: |s| < 2^51, so s + 1.5 2^52 lies in [2^52, 2^53), where the float sum
        # is s rounded to an integer; its bits less those of 1.5 2^52 are that integer
        r = s + _MAGIC
        idx = r.view(np.int64)
        idx -= _MAGIC_BITS
        g = self._cd.take(idx, mode="clip")  # (intercept, slope) of the node's tangent: one gather
        p = g.imag * s
        p += g.real
        out = np.rint(p)
        p -= out
        np.abs(p, out=p)
        thr = 0.5 - self.margin
        near = np.flatnonzero(p > thr if bounded else ~(p < thr))  # near a half-integer (or NaN): np.tanh decides
        if near.size:
            # z itself, exactly: (s - n) 2^(ACT_BITS + WEIGHT_BITS - TABLE_BITS)
            z = (s.reshape(-1)[near] - float(self._n)) / self._scale
            out.reshape(-1)[near] = self._exact(z)
        return out


_MAGIC = 1.5 * 2.0**52
_MAGIC_BITS = int(np.array(_MAGIC).view(np.int64))
_QTANH = QuantTanh()
_BATCH_ACTIVATION: str | None = None  # batch_activation()'s measurement, once per process


def batch_activation() -> str:
    """The faster way here to compute a batch's hidden activations: ``"table"`` (:class:`QuantTanh`)
    if it takes under 3/4 of the time of ``np.tanh`` with its scaling and rounding on 16384
    typical pre-activations (best of five, alternated), else ``"tanh"``; ``"tanh"`` if the table's
    start-up check failed. Measured on first use, once per process (about a millisecond). Both give
    the same integers, so the choice changes only the time."""
    global _BATCH_ACTIVATION
    if _BATCH_ACTIVATION is None:
        choice = "tanh"
        if _QTANH.ok:
            q = _QTANH
            z = np.rint(np.random.default_rng(1).normal(0.0, 2.5, 16384) / q._zu)
            best = {"tanh": np.inf, "table": np.inf}
            for _ in range(5):
                t0 = time.perf_counter()
                q(z)
                t1 = time.perf_counter()
                h = z * q._zu
                np.tanh(h, out=h)
                h *= q._a
                np.rint(h, out=h)
                t2 = time.perf_counter()
                best["table"] = min(best["table"], t1 - t0)
                best["tanh"] = min(best["tanh"], t2 - t1)
            if best["table"] < 0.75 * best["tanh"]:
                choice = "table"
        _BATCH_ACTIVATION = choice
    return _BATCH_ACTIVATION


class FixedPointMLP:
    """Exact, batch-size-independent inference of an ``MLPParams`` network (see module docstring).

    Inputs are given already quantized: ``q = rint(f * 2^ACT_BITS)`` (use ``quantize``). The first
    layer accepts an extra integer ``offset`` (units 2^-(ACT_BITS+WEIGHT_BITS)) added to its
    pre-activation; the tracker uses it to fold its current target into the first layer.
    """

    def __init__(self, params: MLPParams) -> None:
        self.params = params
        a, w = 2.0**ACT_BITS, 2.0**WEIGHT_BITS
        self.act_unit = a
        """Hidden activations are integers in units of 1/act_unit."""
        self.z_unit = 2.0 ** -(ACT_BITS + WEIGHT_BITS)
        """Pre-activations are integers in units of z_unit."""
        self.W = tuple(np.rint(W * w) for W in params.weights)
        self.b = tuple(np.rint(b * w * a) for b in params.biases)
        self.out_scale = float(params.out_scale)
        # hidden layers 2.. in QuantTanh's table units (exact: |partial sums| < 2^52, see check_exact)
        self._Wt = tuple(W * _QTANH._scale for W in self.W)
        self._bt = tuple(b * _QTANH._scale + float(_QTANH._n) for b in self.b)
        self._width = max(W.shape[1] for W in self.W)
        #: layer i >= 1 fed by activations (|h| <= act_unit): its table units are finite and far below 2^50
        self._bounded = tuple(i > 0 and float(np.max(a * np.abs(W).sum(axis=0) + np.abs(b))) * _QTANH._scale
                              + _QTANH._n < 2.0**50 for i, (W, b) in enumerate(zip(self.W, self.b, strict=True)))
        # every layer in np.tanh's units: the weights and biases times z_unit (a power of two, so
        # the same exact sums scaled, bit for bit: the products give tanh's argument directly)
        self._Wz = tuple(W * self.z_unit for W in self.W)
        self._bz = tuple(b * self.z_unit for b in self.b)
        self._Wz_cols = tuple(tuple(np.ascontiguousarray(W[:, j]) for j in range(W.shape[1])) for W in self._Wz)
        #: check_exact has proved a bound on the inputs (see forward's ``within_checked``)
        self._checked_inputs = False
        self._batch_path: str | None = None  # batch_path, fixed on first use

    @property
    def batch_path(self) -> str:
        """How this network computes a batch's hidden activations (:data:`BATCH_ACTIVATIONS`):
        :func:`batch_activation`'s choice, fixed for the network on first use (so the offsets
        :meth:`offset_table` gave stay in the units its batches use)."""
        if self._batch_path is None:
            self._batch_path = batch_activation()
        return self._batch_path

    def set_batch_path(self, path: str) -> None:
        """Fix :attr:`batch_path` (``"table"`` needs the table's start-up check to have passed);
        call it before :meth:`offset_table`. The outputs are the same either way."""
        if path not in BATCH_ACTIVATIONS or (path == "table" and not _QTANH.ok):
            raise ValueError(f"batch activation must be one of {BATCH_ACTIVATIONS} (table only if checked), "
                             f"got {path!r}")
        self._batch_path = path

    def quantize(self, F: np.ndarray) -> np.ndarray:
        """Features ``F`` as integers in units of 2^-ACT_BITS (round half to even)."""
        return np.rint(np.asarray(F, dtype=np.float64) * self.act_unit)

    def check_exact(self, q_bound: np.ndarray, offset_bound: float = 0.0) -> float:
        """Largest possible |partial sum| over all layers, given |q_j| <= q_bound[j].

        Raises ValueError if it could reach 2^52, where float64 sums of integers stop being exact.
        """
        bound = np.asarray(q_bound, dtype=np.float64)
        worst = 0.0
        for i, (W, b) in enumerate(zip(self.W, self.b, strict=True)):
            extra = offset_bound if i == 0 else 0.0
            z = bound @ np.abs(W) + np.abs(b) + extra
            worst = max(worst, float(z.max()))
            bound = np.full(W.shape[1], self.act_unit)
        if not worst < _EXACT_LIMIT:
            raise ValueError(f"fixed-point MLP could overflow exact float64 sums ({worst:.3g})")
        # |pre-activations| < 2^52 in z units is |table units| < 2^25 + centre: far below 2^50
        self._checked_inputs = True
        return worst

    def offset_table(self, offset: np.ndarray) -> np.ndarray:
        """A first-layer ``offset`` (integers, |offset| < 2^52) in the units of this network's
        :attr:`batch_path`, exactly, for :meth:`forward`'s ``offset_table``: :class:`QuantTanh`'s
        table units, or np.tanh's (times z_unit)."""
        offset = np.asarray(offset, dtype=np.float64)
        return _QTANH.table_units(offset) if self.batch_path == "table" else offset * self.z_unit

    def forward(self, q: np.ndarray, offset: np.ndarray | None = None,
                offset_table: np.ndarray | None = None, within_checked: bool = False) -> np.ndarray:
        """Outputs for quantized inputs ``q`` (n_in,) or (N, n_in); exact for each row.
        ``offset_table``: ``offset_table(offset)``, given by a caller that keeps it, so a batch's
        first layer comes out in its activation's units directly (the same numbers, one or two
        passes fewer).
        A large batch is evaluated in blocks of rows (each row's numbers are its own, so the same
        outputs), whose layers stay in the core's cache: :data:`BLOCK_VALUES`.
        ``within_checked``: the caller's inputs and offsets are within the bounds :meth:`check_exact`
        was given (a clipped input, an offset of a bounded target), so the first layer's
        pre-activations need no clipping into the activation table either (a NaN input gives NaN
        either way)."""
        if q.ndim == 2:
            nb = -(-q.shape[0] * self._width // BLOCK_VALUES)
            if nb > 1:
                R = q.shape[0]
                rows = -(-R // nb)
                out = np.empty((R, self.W[-1].shape[1]))
                for a in range(0, R, rows):
                    b = min(R, a + rows)
                    out[a:b] = self._forward(q[a:b], None if offset is None else offset[a:b],
                                             None if offset_table is None else offset_table[a:b],
                                             within_checked)
                return out
        return self._forward(q, offset, offset_table, within_checked)

    def _forward(self, q: np.ndarray, offset: np.ndarray | None = None,
                 offset_table: np.ndarray | None = None, within_checked: bool = False) -> np.ndarray:
        L = len(self.W)
        batch = q.size // max(1, q.shape[-1]) * self.W[0].shape[1] >= QTANH_MIN_SIZE
        if batch and L > 1 and self.batch_path == "table":
            return self._forward_table(q, offset, offset_table, within_checked)
        # np.tanh: every product in tanh's units (weights times z_unit: the same exact sums, scaled)
        z = q @ self._Wz[0]
        if offset is None:
            z += self._bz[0]
        elif offset_table is not None and self.batch_path == "tanh":
            z += offset_table
        else:
            z += offset * self.z_unit
        for i in range(1, L):
            # h = rint(tanh(z) act_unit), z in tanh's units, in place (less memory traffic)
            np.tanh(z, out=z)
            z *= self.act_unit
            np.rint(z, out=z)
            z = self._product(z, i)
            z += self._bz[i]
        np.tanh(z, out=z)
        z *= self.out_scale
        return z

    def _product(self, h: np.ndarray, i: int) -> np.ndarray:
        """h @ _Wz[i]; for a batch into a narrow layer (the output's few numbers) one matrix-vector
        product per output, cheaper than the matrix product there (its sums are exact either way)."""
        W = self._Wz[i]
        if h.ndim != 2 or W.shape[1] > 2 or h.shape[0] < 64:
            return h @ W
        out = np.empty((h.shape[0], W.shape[1]))
        for j in range(W.shape[1]):
            np.matmul(h, self._Wz_cols[i][j], out=out[:, j])
        return out

    def _forward_table(self, q: np.ndarray, offset: np.ndarray | None, offset_table: np.ndarray | None,
                       within_checked: bool) -> np.ndarray:
        """:meth:`_forward` with the hidden activations from :class:`QuantTanh` (the same integers)."""
        L = len(self.W)
        if offset is None or offset_table is not None:
            # q W0 + offset in table units: q W0 scaled by a power of two, exactly (|sums| < 2^52)
            z = q @ self._Wt[0]
            z += self._bt[0] if offset is None else offset_table
            z = _QTANH.from_table_units(z, within_checked and self._checked_inputs)
        else:
            z = q @ self.W[0]
            z += offset
            z = _QTANH.from_table_units(_QTANH.table_units(z), within_checked and self._checked_inputs)
        for i in range(1, L - 1):
            # the next layer's product comes out in table units (its weights scaled by a power of
            # two, the centre in its bias: exact)
            z = z @ self._Wt[i]
            z += self._bt[i]
            z = _QTANH.from_table_units(z, self._bounded[i])
        z = self._product(z, L - 1)
        z += self._bz[L - 1]
        np.tanh(z, out=z)
        z *= self.out_scale
        return z


def save_params(
    file: str | Path | IO[bytes], params: MLPParams, **extra: np.ndarray | str | float
) -> None:
    """Write ``params`` (float64) and ``extra`` entries to a compressed ``.npz``."""
    arrays: dict[str, np.ndarray] = {"out_scale": np.array(params.out_scale)}
    for i, (W, b) in enumerate(zip(params.weights, params.biases, strict=True)):
        arrays[f"W{i}"] = np.asarray(W, dtype=np.float64)
        arrays[f"b{i}"] = np.asarray(b, dtype=np.float64)
    for key, value in extra.items():
        arrays[key] = np.asarray(value)
    np.savez_compressed(file, **arrays)  # type: ignore[arg-type]


def load_params(file: str | Path | IO[bytes]) -> tuple[MLPParams, dict[str, np.ndarray]]:
    """Read what ``save_params`` wrote: (params, the extra entries). No pickles are loaded."""
    with np.load(file, allow_pickle=False) as data:
        entries = {key: data[key] for key in data.files}
    n = 0
    while f"W{n}" in entries:
        n += 1
    if n == 0 or "out_scale" not in entries:
        raise ValueError("not an MLP weights file (no W0 or out_scale)")
    weights = tuple(entries.pop(f"W{i}").astype(np.float64) for i in range(n))
    biases = tuple(entries.pop(f"b{i}").astype(np.float64) for i in range(n))
    out_scale = float(entries.pop("out_scale"))
    return MLPParams(weights, biases, out_scale), entries
