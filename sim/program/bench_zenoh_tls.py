"""What mutual TLS, the ACL and end-to-end sealing cost per step: state -> setpoint round trips.

    safesec bench --trust [--trust-steps 2000]      (or python -m sim.program.bench_zenoh_tls [--n 2000])

The guard side is the real :class:`~guard.ai.zenoh_link.AiLink`; the AI is a zenoh session on
127.0.0.1 answering each ``<ns>/state`` with a setpoint from its callback thread (as
``safesec agent`` does; with end to end it opens the sealed state and seals and signs its
answer, :class:`guard.trust.e2e.AiEnd`). One round trip is ``publish_state`` to
``wait_setpoint`` returning, on the guard's clock. Three transports: plain TCP, mutual TLS with
the ACL, and the same with the end-to-end layer (what ``--keys`` runs), measured in alternating
blocks so machine noise hits them alike; the figures are the median and the 99th percentile in
microseconds, and the end-to-end layer's added latency per step is the difference of the medians.
"""

from __future__ import annotations

import argparse
import json
import socket
import tempfile
import time
from typing import Any

import numpy as np

from guard.ai.session import matched, open_session
from guard.ai.zenoh_link import AiLink
from guard.trust.e2e import AiEnd, GuardEnd
from guard.trust.keys import KeyDir, init_keys

NS_ID = "uav1"  # the vehicle a single-vehicle key directory is bound to


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Pair:
    def __init__(self, keys: KeyDir | None, e2e: bool = False) -> None:
        proto = "tcp" if keys is None else "tls"
        ep = f"{proto}/127.0.0.1:{_port()}"
        ns = f"safesec/{NS_ID}"
        session = open_session([ep], [], keys=keys, role="guard", namespace=ns)
        self.link = AiLink(session, NS_ID, e2e=GuardEnd(keys, ns) if keys is not None and e2e else None)
        self.end = AiEnd(keys, ns) if keys is not None and e2e else None
        self.ai = open_session([], [ep], keys=keys, role="ai", namespace=ns)
        self.pub = self.ai.declare_publisher(f"{ns}/ai/setpoint", express=True)
        self.sub = self.ai.declare_subscriber(f"{ns}/state", self._answer)
        end = time.monotonic() + 20
        while not (matched(self.pub) and matched(self.link._pub_state)):
            if time.monotonic() > end:
                raise SystemExit(f"{proto}: sessions never matched")
            time.sleep(0.01)
        self.k = 0

    def _answer(self, sample: Any) -> None:
        data = sample.payload.to_bytes()
        if self.end is None:
            k = json.loads(data)["k"]
            self.pub.put(json.dumps({"k": k, "accel": [0.0, 0.0]}))
        else:
            k = self.end.open_state(data)["k"]
            self.pub.put(self.end.seal_setpoint(k, json.dumps({"k": k, "accel": [0.0, 0.0]}).encode()))

    def round_trip(self) -> float | None:
        self.k += 1
        self.link.open_step(self.k)
        t0 = time.perf_counter()
        self.link.publish_state(self.k, 0.0, [0.0, 0.0, 0.0, 0.0])
        p = self.link.wait_setpoint(self.k, time.monotonic() + 1.0)
        return None if p.accel is None else time.perf_counter() - t0

    def close(self) -> None:
        self.sub.undeclare()
        self.pub.undeclare()
        self.ai.close()
        self.link.close()


def bench_trust(n: int = 2000) -> dict[str, Any]:
    """Round trips per transport (see the module doc): {name: {n, lost, p50_us, p99_us}} and the
    added medians ``tls_acl_added_us`` (over TCP) and ``e2e_added_us`` (over TLS + ACL)."""
    with tempfile.TemporaryDirectory() as d:
        init_keys(d)
        keys = KeyDir.load(d, identities=("guard", "ai"))
        pairs = {"tcp": _Pair(None), "tls+acl": _Pair(keys), "tls+acl+e2e": _Pair(keys, e2e=True)}
        times: dict[str, list[float]] = {name: [] for name in pairs}
        lost = dict.fromkeys(pairs, 0)
        try:
            for _ in range(50):  # warm up
                for p in pairs.values():
                    p.round_trip()
            block = 100
            for _ in range(max(1, n // block)):
                for name, p in pairs.items():
                    for _ in range(block):
                        rt = p.round_trip()
                        if rt is None:
                            lost[name] += 1
                        else:
                            times[name].append(rt)
        finally:
            for p in pairs.values():
                p.close()
    out: dict[str, Any] = {}
    for name, ts in times.items():
        us = np.array(ts) * 1e6
        out[name] = {"n": len(us), "lost": lost[name], "p50_us": round(float(np.median(us)), 1),
                     "p99_us": round(float(np.percentile(us, 99)), 1)}  # fmt: skip
    out["tls_acl_added_us"] = round(out["tls+acl"]["p50_us"] - out["tcp"]["p50_us"], 1)
    out["e2e_added_us"] = round(out["tls+acl+e2e"]["p50_us"] - out["tls+acl"]["p50_us"], 1)
    out["e2e_ops_us"] = _ops(n)
    return out


def _ops(n: int) -> dict[str, float]:
    """Median us of each end-to-end operation of one step, in process (no transport)."""
    with tempfile.TemporaryDirectory() as d:
        init_keys(d)
        keys = KeyDir.load(d, identities=("guard", "ai"))
        g, a = GuardEnd(keys, f"safesec/{NS_ID}"), AiEnd(keys, f"safesec/{NS_ID}")
        x = [0.1, -0.2, 0.3, -0.4]
        times: dict[str, list[float]] = {"seal_state": [], "open_state": [], "seal_setpoint": [], "open_setpoint": []}
        for k in range(n):
            t0 = time.perf_counter()
            wire = g.seal_state(k, 0.0, x)
            t1 = time.perf_counter()
            a.open_state(wire)
            t2 = time.perf_counter()
            env = a.seal_setpoint(k, json.dumps({"k": k, "accel": [0.0, 0.0]}).encode())
            t3 = time.perf_counter()
            assert g.open_setpoint(env).reason == "ok"
            t4 = time.perf_counter()
            for name, dt in zip(times, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
                times[name].append(dt)
    ops = {name: round(float(np.median(ts)) * 1e6, 1) for name, ts in times.items()}
    ops["total"] = round(sum(ops.values()), 1)
    return ops


def print_trust(res: dict[str, Any]) -> None:
    for name in ("tcp", "tls+acl", "tls+acl+e2e"):
        r = res[name]
        print(f"{name:12s} n={r['n']} lost={r['lost']} median {r['p50_us']:.0f} us  p99 {r['p99_us']:.0f} us")
    print(f"TLS+ACL costs {res['tls_acl_added_us']:+.0f} us per round trip (median); "
          f"end to end adds {res['e2e_added_us']:+.0f} us per step (median)")  # fmt: skip
    ops = res["e2e_ops_us"]
    print("end-to-end operations per step, in process (median us): "
          + ", ".join(f"{k} {v:g}" for k, v in ops.items()))  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim.program.bench_zenoh_tls", description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="round trips per transport (default 2000)")
    args = ap.parse_args(argv)
    print_trust(bench_trust(args.n))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
