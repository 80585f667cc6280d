"""What mutual TLS and the ACL cost per message: state -> setpoint round trips, TCP vs TLS.

    python -m sim.program.bench_zenoh_tls [--n 2000]

The guard side is the real :class:`~guard.ai.zenoh_link.AiLink`; the AI is a zenoh session on
127.0.0.1 answering each ``<ns>/state`` with a setpoint from its callback thread (as
``safesec agent`` does). One round trip is ``publish_state`` to ``wait_setpoint`` returning, on
the guard's clock. Both transports are measured in alternating blocks so machine noise hits
them alike; the figures are the median and the 99th percentile in microseconds.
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
from guard.trust.keys import KeyDir, init_keys

NS_ID = "bench"


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Pair:
    def __init__(self, keys: KeyDir | None) -> None:
        proto = "tcp" if keys is None else "tls"
        ep = f"{proto}/127.0.0.1:{_port()}"
        ns = f"safesec/{NS_ID}"
        self.link = AiLink.open(NS_ID, [ep], [], keys=keys)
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
        k = json.loads(sample.payload.to_bytes())["k"]
        self.pub.put(json.dumps({"k": k, "accel": [0.0, 0.0]}))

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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim.program.bench_zenoh_tls", description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="round trips per transport (default 2000)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        init_keys(d)
        pairs = {"tcp": _Pair(None), "tls+acl": _Pair(KeyDir.load(d))}
        times: dict[str, list[float]] = {name: [] for name in pairs}
        lost = dict.fromkeys(pairs, 0)
        for _ in range(50):  # warm up
            for p in pairs.values():
                p.round_trip()
        block = 100
        for _ in range(max(1, args.n // block)):
            for name, p in pairs.items():
                for _ in range(block):
                    rt = p.round_trip()
                    if rt is None:
                        lost[name] += 1
                    else:
                        times[name].append(rt)
        for p in pairs.values():
            p.close()
    for name, ts in times.items():
        us = np.array(ts) * 1e6
        print(
            f"{name:8s} n={len(us)} lost={lost[name]} median {np.median(us):.0f} us  p99 {np.percentile(us, 99):.0f} us"
        )
    med = {name: float(np.median(ts)) * 1e6 for name, ts in times.items()}
    print(f"TLS+ACL costs {med['tls+acl'] - med['tcp']:+.0f} us per round trip (median)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
