"""Train the ``tracker`` network by imitation of the expert tracking law; write its weights.

    python -m sim.agents.train_tracker            # writes sim/agents/data/tracker.npz
    python -m sim.agents.train_tracker --check    # retrain, compare with the shipped weights

Behaviour cloning with DAgger (Ross et al., 2011), plain numpy (``mlp.py``):

1. data: random (target error, velocity) pairs per axis over a wide box, plus states of expert
   rollouts (targets drawn as the agent draws them), all labelled by ``expert_accel``;
2. fit the MLP (MSE, Adam, minibatches, cosine learning-rate decay);
3. DAgger rounds: roll out the current network (the deployed fixed-point agent), label the states it
   visits with the expert, add them to the data, and fit again.

Everything is drawn from generators spawned from ``TrainConfig.seed``: the same seed on the same
machine and BLAS thread count gives the same weights (float64 BLAS rounding may differ elsewhere).
The file stores the float64 weights, feature scales, expert gains and a JSON ``meta`` with the
config and the measured figures (imitation error, unguarded violation rate).

Also here: ``rollout`` (the model x+ = A x + B u of the paper's quadrotor (II.9), unguarded) and
``sample_initial`` (X0 of Section II), which the evaluation and the tests use.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import certificates.model
from sim.agents.mlp import (
    Adam,
    MLPParams,
    backward,
    forward,
    forward_train,
    init_params,
    load_params,
    save_params,
)
from sim.agents.tracker import (
    ExpertGains,
    TrackerAgent,
    TrackerOptions,
    TrackerWeights,
    expert_accel,
    features,
    shipped_weights_path,
)

__all__ = [
    "DT",
    "TrainConfig",
    "double_integrator",
    "evaluate",
    "main",
    "rollout",
    "sample_initial",
    "train",
]

DT = 0.1
"""Control period of the paper's quadrotor, s."""


def double_integrator(dt: float = DT) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of (II.9): the exact zero-order-hold double integrator per axis.

    State x = [p_n, v_n, p_e, v_e], input u = [a_n, a_e]; x+ = A x + B u.
    """
    return certificates.model.double_integrator(dt, 2)


def sample_initial(rng: np.random.Generator, n: int, secret_fraction: float = 1.0) -> np.ndarray:
    """n initial states from X0 of Section II; a ``secret_fraction`` of them from X0 ∩ Xs.

    Non-secret box [-0.5, 0] x {0} x [-0.05, 0.05] x {0}; secret box
    [0, 0.5] x [-0.85, 0.85] x [-0.3, 0.3] x [-0.85, 0.85].
    """
    secret = rng.random(n) < secret_fraction
    lo_s, hi_s = np.array([0.0, -0.85, -0.3, -0.85]), np.array([0.5, 0.85, 0.3, 0.85])
    lo_n, hi_n = np.array([-0.5, 0.0, -0.05, 0.0]), np.array([0.0, 0.0, 0.05, 0.0])
    u = rng.random((n, 4))
    return np.where(secret[:, None], lo_s + u * (hi_s - lo_s), lo_n + u * (hi_n - lo_n))


def rollout(
    agent: TrackerAgent, X0: np.ndarray, seeds: Sequence[int], steps: int, expert: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Unguarded batch rollout: states (N, steps + 1, 4) and the targets (N, steps, 2) chased.

    With ``expert=True`` the expert law flies the agent's target schedule instead of the network.
    """
    A, B = double_integrator()
    n = X0.shape[0]
    traj = np.empty((n, steps + 1, 4))
    targets = np.empty((n, steps, 2))
    traj[:, 0] = X0
    agent.reset_batch(X0, seeds)
    X = X0
    for k in range(steps):
        targets[:, k] = agent.targets_at(k)
        if expert:
            U = expert_accel(targets[:, k] - X[:, [0, 2]], X[:, [1, 3]], agent.weights.gains)
        else:
            U = agent.act_batch(k, X)
        X = X @ A.T + U @ B.T
        traj[:, k + 1] = X
    return traj, targets


@dataclass(frozen=True)
class TrainConfig:
    """Everything that determines the trained weights."""

    seed: int = 0
    hidden: tuple[int, ...] = (64, 64)
    feature_scale: tuple[float, float, float, float] = (50.0, 5.0, 50.0, 5.0)
    gains: ExpertGains = field(default_factory=ExpertGains)
    n_random: int = 100_000  # random (error, velocity) samples
    episodes: int = 100  # expert episodes, and learner episodes per DAgger round
    episode_steps: int = 600
    adam_steps: tuple[int, ...] = (5000, 2000, 2000, 3000)  # round 0 (cloning), then DAgger
    batch: int = 1024
    lr: float = 3e-3
    lr_final: float = 5e-5


def _random_samples(
    rng: np.random.Generator, n: int, gains: ExpertGains
) -> tuple[np.ndarray, np.ndarray]:
    """n random per-axis (error, velocity) pairs, both axes: E (n, 2), V (n, 2)."""
    m = 2 * n
    pick = rng.random(m)
    E = np.where(
        pick < 0.4,
        rng.uniform(-40.0, 40.0, m),
        np.where(pick < 0.8, rng.uniform(-300.0, 300.0, m), rng.normal(0.0, 3.0, m)),
    )
    near = rng.random(m) < 0.4
    v_des = np.clip(gains.k * E, -gains.vmax, gains.vmax)
    V = np.where(near, v_des + rng.normal(0.0, 0.7, m), rng.uniform(-7.0, 7.0, m))
    return E.reshape(n, 2), V.reshape(n, 2)


def _data_from_rollout(
    traj: np.ndarray, targets: np.ndarray, scale: np.ndarray, gains: ExpertGains
) -> tuple[np.ndarray, np.ndarray]:
    """Features and expert labels of every visited state."""
    X = traj[:, :-1].reshape(-1, 4)
    T = targets.reshape(-1, 2)
    F = features(X, T, scale)
    Y = expert_accel(T - X[:, [0, 2]], X[:, [1, 3]], gains)
    return F, Y


def _episode_starts(rng: np.random.Generator, n: int) -> np.ndarray:
    """Training starts: X0 (both boxes) for two thirds, anywhere in the safe box for the rest."""
    X0 = sample_initial(rng, n, secret_fraction=0.5)
    wide = rng.random(n) < 1.0 / 3.0
    anywhere = rng.uniform([-100.0, -3.0, -100.0, -3.0], [100.0, 3.0, 100.0, 3.0], size=(n, 4))
    return np.where(wide[:, None], anywhere, X0)


def _fit(
    arrays: list[np.ndarray],
    adam: Adam,
    F: np.ndarray,
    Y: np.ndarray,
    config: TrainConfig,
    rng: np.random.Generator,
    step0: int,
    steps: int,
    total: int,
    out_scale: float,
) -> float:
    """``steps`` Adam steps on minibatches of (F, Y); returns the mean loss of the last 100."""
    losses = []
    for s in range(step0, step0 + steps):
        lr = config.lr_final + 0.5 * (config.lr - config.lr_final) * (1 + np.cos(np.pi * s / total))
        idx = rng.integers(0, F.shape[0], size=config.batch)
        params = MLPParams.from_arrays(arrays, out_scale)
        out, cache = forward_train(params, F[idx])
        err = out - Y[idx]
        losses.append(float(np.mean(err**2)))
        grads = backward(params, cache, 2.0 * err / err.size)
        adam.step(arrays, grads, lr)
    return float(np.mean(losses[-100:]))


def _agent(arrays: list[np.ndarray], config: TrainConfig, out_scale: float) -> TrackerAgent:
    weights = TrackerWeights(
        MLPParams.from_arrays([a.copy() for a in arrays], out_scale),
        np.array(config.feature_scale),
        config.gains,
    )
    return TrackerAgent(TrackerOptions(), weights)


def train(config: TrainConfig, log: bool = False) -> tuple[MLPParams, dict[str, Any]]:
    """Train per ``config``; returns the parameters and a log of the losses per round."""
    root = np.random.SeedSequence(config.seed)
    r_init, r_data, r_batch, r_roll = (np.random.default_rng(s) for s in root.spawn(4))
    scale = np.array(config.feature_scale)
    out_scale = config.gains.amax
    params = init_params((4, *config.hidden, 2), out_scale, r_init)
    arrays = params.arrays()
    adam = Adam([a.shape for a in arrays])

    E, V = _random_samples(r_data, config.n_random, config.gains)
    F = np.empty((config.n_random, 4))
    F[:, [0, 2]], F[:, [1, 3]] = E, V
    F_parts, Y_parts = [F / scale], [expert_accel(E, V, config.gains)]
    expert_agent = _agent(arrays, config, out_scale)  # only its target schedules are used
    seeds = [int(s) for s in r_roll.integers(1_000_000, 2_000_000, size=config.episodes)]
    traj, targets = rollout(
        expert_agent,
        _episode_starts(r_roll, config.episodes),
        seeds,
        config.episode_steps,
        expert=True,
    )
    Fr, Yr = _data_from_rollout(traj, targets, scale, config.gains)
    F_parts.append(Fr)
    Y_parts.append(Yr)

    total = sum(config.adam_steps)
    step0 = 0
    history = []
    for rnd, steps in enumerate(config.adam_steps):
        if rnd:  # DAgger: states the current (deployed, fixed-point) network visits
            agent = _agent(arrays, config, out_scale)
            seeds = [int(s) for s in r_roll.integers(1_000_000, 2_000_000, size=config.episodes)]
            X0 = _episode_starts(r_roll, config.episodes)
            traj, targets = rollout(agent, X0, seeds, config.episode_steps)
            Fr, Yr = _data_from_rollout(traj, targets, scale, config.gains)
            F_parts.append(Fr)
            Y_parts.append(Yr)
        F_all, Y_all = np.concatenate(F_parts), np.concatenate(Y_parts)
        loss = _fit(arrays, adam, F_all, Y_all, config, r_batch, step0, steps, total, out_scale)
        step0 += steps
        history.append({"round": rnd, "samples": int(F_all.shape[0]), "loss": loss})
        if log:
            print(
                f"round {rnd}: {F_all.shape[0]} samples, {steps} Adam steps, mse {loss:.2e}",
                flush=True,
            )
    return MLPParams.from_arrays(arrays, out_scale), {"rounds": history}


def evaluate(
    weights: TrackerWeights, runs: int = 300, steps: int = 600, seed: int = 0
) -> dict[str, float]:
    """Imitation error and unguarded safety of the deployed (fixed-point) agent.

    Rollouts: ``runs`` episodes of ``steps`` from X0 ∩ Xs (the campaign's secret starts), episode i
    with seed i, starts from ``default_rng(seed)``; plus a held-out random set.
    """
    agent = TrackerAgent(TrackerOptions(), weights)
    gains, scale = weights.gains, weights.feature_scale
    rng = np.random.default_rng([seed, 0xE7A1])
    X0 = sample_initial(rng, runs)
    traj, targets = rollout(agent, X0, list(range(runs)), steps)
    F, Y = _data_from_rollout(traj, targets, scale, gains)
    X = traj[:, :-1].reshape(-1, 4)
    U_fixed = agent.policy(X, targets.reshape(-1, 2))  # the deployed network at visited states
    U_float = forward(weights.params, F)  # the float network it was trained as
    err_policy = U_fixed - Y
    E, V = _random_samples(rng, 50_000, gains)
    Fh = np.empty((50_000, 4))
    Fh[:, [0, 2]], Fh[:, [1, 3]] = E, V
    err_random = forward(weights.params, Fh / scale) - expert_accel(E, V, gains)
    speed = np.abs(traj[:, 1:, [1, 3]]).max(axis=2)
    pos = np.abs(traj[:, 1:, [0, 2]]).max(axis=2)
    v_bad, p_bad = speed > 3.0, pos > 100.0
    first_v = np.where(v_bad.any(axis=1), v_bad.argmax(axis=1) + 1, steps + 1)
    return {
        "rollout_runs": runs,
        "rollout_steps": steps,
        "imitation_rmse_on_policy": float(np.sqrt(np.mean(err_policy**2))),
        "imitation_p99_abs_on_policy": float(np.quantile(np.abs(err_policy), 0.99)),
        "imitation_max_abs_on_policy": float(np.abs(err_policy).max()),
        "imitation_rmse_random": float(np.sqrt(np.mean(err_random**2))),
        "imitation_max_abs_random": float(np.abs(err_random).max()),
        "fixed_point_max_abs_diff": float(np.abs(U_fixed - U_float).max()),
        "unguarded_violate_v_frac": float(v_bad.any(axis=1).mean()),
        "unguarded_violate_p_frac": float(p_bad.any(axis=1).mean()),
        "unguarded_violate_any_frac": float((v_bad | p_bad).any(axis=1).mean()),
        "first_v_violation_step_median": float(np.median(first_v)),
        "max_speed": float(speed.max()),
    }


def _config_meta(config: TrainConfig) -> dict[str, Any]:
    meta = dataclasses.asdict(config)
    meta["gains"] = dataclasses.asdict(config.gains)
    return meta


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: train, evaluate, write (or ``--check`` against) the weights file."""
    parser = argparse.ArgumentParser(
        prog="python -m sim.agents.train_tracker", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--out", type=Path, default=None, help="output .npz (default: shipped)")
    parser.add_argument("--seed", type=int, default=TrainConfig.seed, help="training seed")
    parser.add_argument(
        "--check",
        action="store_true",
        help="retrain and compare with the weights file instead of writing it",
    )
    args = parser.parse_args(argv)
    out = args.out or shipped_weights_path()
    config = TrainConfig(seed=args.seed)

    t0 = time.perf_counter()
    params, history = train(config, log=True)
    seconds = time.perf_counter() - t0
    weights = TrackerWeights(params, np.array(config.feature_scale), config.gains)
    metrics = evaluate(weights)
    print(f"trained in {seconds:.1f} s")
    for key, value in metrics.items():
        print(f"  {key}: {value:.4g}")

    if args.check:
        old, _ = load_params(out)
        diff = max(
            float(np.abs(a - b).max()) for a, b in zip(old.arrays(), params.arrays(), strict=True)
        )
        print(f"max |weight difference| vs {out}: {diff:.3g}")
        return 0 if diff == 0.0 else 1

    meta = {
        "config": _config_meta(config),
        "training": history,
        "metrics": metrics,
        "trainer": "python -m sim.agents.train_tracker",
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    save_params(
        out,
        params,
        feature_scale=np.array(config.feature_scale),
        gains=config.gains.as_array(),
        meta=json.dumps(meta, sort_keys=True),
    )
    print(f"wrote {out} ({out.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
