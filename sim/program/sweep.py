"""``safesec campaign --sweep KEY=V1,V2,...``: the campaign over a grid of settings, one table.

Keys: ``agent`` (tracker, random, adversarial), ``disturbance`` (a per-step bound: one number, or one
per state joined with ``:``; ``none`` or 0 for no disturbance), ``witness-policy`` (paper, central),
``loss-timeout`` (COM_OF_LOSS_T in s for the dead-man gate; ``none`` for no gate), ``budget`` (``on``:
the vehicle at the extremes of the certificate's mismatch budget, decided on measured states with the
budget's levels, as ``--budget``; ``off``: the model's vehicle; ``on`` takes no ``disturbance``). Several
``--sweep`` make a grid (every combination); a key not swept takes its flag's value. Every
combination runs the same runs (initial states and agent seeds); the unguarded arm is run once per
agent. Each rate has its 95 % interval and the number of runs it rests on beside it: Wilson's
interval for run rates (safe, opaque, revealed), and for step rates (accepted, rejected) the
interval of the mean of the per-run rates (the runs are independent, the steps of one run are not).
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np

from certificates import Certificate
from certificates.errors import ConfigError
from guard.decide.deadman import DeadmanCheck
from guard.decide.robust import make_supervisor
from sim.program.outputs import pyplot

__all__ = ["KEYS", "parse_sweeps", "plot_sweep", "sweep_table"]

KEYS = ("agent", "disturbance", "witness-policy", "loss-timeout", "budget")


def _none(v: str) -> bool:
    return v.strip().lower() in ("none", "off", "")


def _parse_value(key: str, v: str, cert: Certificate) -> Any:
    from sim.agents import AGENTS

    v = v.strip()
    if key == "agent":
        if v not in AGENTS:
            raise ConfigError(f"--sweep agent: unknown agent {v!r} (choose from {', '.join(AGENTS)})")
        return v
    if key == "witness-policy":
        if v not in ("paper", "central"):
            raise ConfigError(f"--sweep witness-policy: {v!r} is not paper or central")
        return v
    if key == "disturbance":
        if _none(v):
            return None
        try:
            vals = [float(x) for x in v.split(":")]
        except ValueError as err:
            raise ConfigError(f"--sweep disturbance: not a number list: {v!r}") from err
        if len(vals) not in (1, cert.n) or not all(math.isfinite(x) and x >= 0 for x in vals):
            raise ConfigError(f"--sweep disturbance: give 1 or {cert.n} finite numbers >= 0 joined by ':', got {v!r}")
        if max(vals) == 0.0:
            return None
        w = tuple(np.broadcast_to(np.array(vals), (cert.n,)).tolist())
        make_supervisor(cert, "paper", list(w))  # refuse an uncovered bound before running
        return w
    if key == "loss-timeout":
        if _none(v):
            return None
        try:
            t = float(v)
        except ValueError as err:
            raise ConfigError(f"--sweep loss-timeout: not a number: {v!r}") from err
        if not (math.isfinite(t) and 0.0 < t <= 60.0):
            raise ConfigError(f"--sweep loss-timeout: must be in (0, 60] s, got {v!r}")
        try:
            DeadmanCheck(cert, t)
        except ValueError as err:
            raise ConfigError(f"--sweep loss-timeout: {err}") from err
        return t
    if key == "budget":
        low = v.lower()
        if low in ("on", "yes", "true", "1"):
            from certificates.verify import certified_mismatch

            if certified_mismatch(cert) is None:
                raise ConfigError(f"--sweep budget: certificate {cert.name} states no mismatch budget")
            return True
        if low in ("off", "no", "false", "0", "none"):
            return False
        raise ConfigError(f"--sweep budget: {v!r} is not on or off")
    raise ConfigError(f"--sweep: unknown key {key!r} (choose from {', '.join(KEYS)})")  # pragma: no cover


def parse_sweeps(items: list[str], cert: Certificate, base: dict[str, list[Any]]) -> list[dict[str, Any]]:
    """The grid of combinations: ``items`` are the KEY=V1,V2 strings, ``base`` the flags' values
    (a list per key; the witness policy may already be two). One dict per combination."""
    axes = {k: list(v) for k, v in base.items()}
    seen: set[str] = set()
    for item in items:
        key, sep, vals = item.partition("=")
        key = key.strip().replace("_", "-")
        if not sep or key not in KEYS:
            raise ConfigError(f"--sweep {item!r}: expected KEY=V1,V2,... with KEY one of {', '.join(KEYS)}")
        if key in seen:
            raise ConfigError(f"--sweep {key} given twice")
        seen.add(key)
        parsed = [_parse_value(key, v, cert) for v in vals.split(",")]
        if not parsed:
            raise ConfigError(f"--sweep {item!r}: no values")  # pragma: no cover
        axes[key] = list(dict.fromkeys(parsed))  # in order, duplicates dropped
    axes.setdefault("budget", [False])
    combos = [dict(zip(KEYS, combo, strict=True)) for combo in itertools.product(*(axes[k] for k in KEYS))]
    for c in combos:
        if c["budget"] and c["disturbance"] is not None:
            raise ConfigError("--sweep budget=on: the budget brings its own disturbance; sweep it with "
                              "disturbance=none (or give no --disturbance)")
    return combos


def _fmt(v: Any) -> str:
    if v is None:
        return "none"
    if isinstance(v, bool):
        return "on" if v else "off"
    if isinstance(v, tuple | list):  # a disturbance bound per state (a list once read back from JSON)
        return ":".join(f"{x:g}" for x in v) if len(set(v)) > 1 else f"{v[0]:g}"
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def _ci(row: dict[str, Any], key: str) -> str:
    lo, hi = row["ci95"][key]
    return f"{row[key]:6.2f} [{lo:.2f}, {hi:.2f}]"


def sweep_table(res: dict[str, Any]) -> str:
    """The sweep as a text table: one line per combination, the columns as wide as their widest
    cell (a per-state disturbance bound or a 100 % interval included) and two spaces apart."""
    rows = res["sweep"]["rows"]
    head = (f"Sweep  ({res['runs']} runs x {res['steps']} steps per combination, seed {res['seed']}, "
            f"{res['certificate']}, {res['seconds']} s); rates in % with 95 % intervals over n = {res['runs']} runs")
    names = ("agent", "witness", "disturbance", "loss", "budget",
             "safe", "opaque", "accepted", "rej. security", "unguarded revealed")
    left = 5  # the settings left-aligned, the rates right-aligned
    cells = [names]
    for r in rows:
        g, u = r["guarded"], r["unguarded"]
        revealed = "-" if u is None else _ci(u, "revealed_pct")  # "-": not run (--guarded-only)
        cells.append((r["agent"], r["witness_policy"], _fmt(r["disturbance"]), _fmt(r["loss_timeout"]),
                      _fmt(r.get("budget", False)), _ci(g, "safe_pct"), _ci(g, "opaque_pct"),
                      _ci(g, "accepted_pct"), _ci(g, "rejected_security_pct"), revealed))
    widths = [max(len(c[i]) for c in cells) for i in range(len(names))]
    out = [head]
    for c in cells:
        out.append("  ".join(v.ljust(w) if i < left else v.rjust(w)
                             for i, (v, w) in enumerate(zip(c, widths, strict=True))).rstrip())
    return "\n".join(out)


def plot_sweep(res: dict[str, Any], path: str) -> None:
    """Accepted, safe and opaque rates per combination, with their 95 % intervals."""
    plt = pyplot()
    rows = res["sweep"]["rows"]
    labels = [f"{r['agent']}\n{r['witness_policy']}\nw={_fmt(r['disturbance'])}\nT={_fmt(r['loss_timeout'])}"
              + ("\nbudget" if r.get("budget") else "")
              for r in rows]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(max(6.0, 1.4 * len(rows)), 5))
    for off, key, color in ((-0.25, "accepted_pct", "tab:blue"), (0.0, "safe_pct", "tab:green"),
                            (0.25, "opaque_pct", "tab:orange")):
        vals = np.array([r["guarded"][key] for r in rows])
        lo = np.array([r["guarded"]["ci95"][key][0] for r in rows])
        hi = np.array([r["guarded"]["ci95"][key][1] for r in rows])
        ax.bar(x + off, vals, width=0.25, color=color, label=key.replace("_pct", " %"),
               yerr=np.vstack([vals - lo, hi - vals]), capsize=3)
    ax.set_xticks(x)
    ax.set_xticklabels(labels, fontsize=7)
    ax.set_ylim(0, 105)
    ax.set_ylabel("% (95 % interval)")
    ax.set_title(f"{res['certificate']}: {res['runs']} runs x {res['steps']} steps per combination")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
