"""``safesec agent NAME``: an AI stand-in as a zenoh peer (DESIGN.md, "zenoh").

It holds the ``<ns>/ai/alive`` liveliness token, subscribes to ``<ns>/state`` and answers each
state ``{"k", "t", "x"}`` with ``<ns>/ai/setpoint`` ``{"k", "accel": [a_n, a_e(, a_d)]}`` for the
same k (one number per axis of the state: 2 in the plane, 3 in 3D), aiming at the input box of
``--certificate`` (default: the shipped quadrotor_2d; give the guard's certificate),
from zenoh's callback thread (no queue: the answer leaves within microseconds of the agent's
``act``). Whatever the agent returns is sent as it is (a hostile agent's None, NaN, string or
wrong length becomes the corresponding JSON), so the guard's defences are exercised for real.
The state is the certificate's: with a response-lag certificate ([p, v, a] per axis) the agent acts
on its position/velocity part (:func:`certificates.model.pv_indices`), as campaigns do.

With ``--keys DIR`` the agent connects as this vehicle's identity (``ai``, or ``ai-<id>`` of a fleet
directory, picked by ``--vehicle-id``) over mutual TLS (default endpoint ``tls/127.0.0.1:7447``),
its own session accepting traffic only from that vehicle's guard (:mod:`guard.trust.zenoh_tls`),
and end to end (:mod:`guard.trust.e2e`): it opens only states its guard sealed and signs every
setpoint (the hostile payloads below too: sealed, so the guard's checks of the inner payload
are what refuses them); ``--zenoh-config FILE`` merges a zenoh json5 file into its config.
Every setpoint carries zenoh source info (publisher id, sequence number), so the guard can log
who sent it.

Test-only hostility on top of the agent (all seeded): ``--malformed-rate`` replaces a step's
answer by raw garbage (not UTF-8, not JSON, oversized, wrong k, ...); ``--flood N`` adds N extra
publications per step; ``--delay S`` answers S seconds late.
"""

from __future__ import annotations

import argparse
import gc
import json
import signal
import sys
import threading
import time
from types import FrameType
from typing import Any

import numpy as np

from certificates.errors import ConfigError
from guard.run.config import DEFAULT_LISTEN

__all__ = ["GARBAGE", "configure", "encode_proposal", "run"]

#: Raw payloads for ``--malformed-rate`` (each must be refused by the guard).
GARBAGE: tuple[bytes, ...] = (
    b"\xff\xfe\x00garbage",  # not UTF-8
    b"{not json",
    b"[1.0, 2.0]",  # not an object
    b'{"k": "0", "accel": [0.0, 0.0]}',  # k not an int
    b'{"k": 0, "accel": [NaN, 0.0]}',
    b'{"k": 0, "accel": [1e999, 0.0]}',  # overflows to inf
    b'{"k": 0, "accel": [true, false]}',
    b'{"k": 0, "accel": [0.0, 0.0, 0.0]}',
    b'{"k": 0}',
    b'{"k": 0, "accel": [0.0, 0.0], "pad": "' + b"x" * 5000 + b'"}',  # oversized
    b"[" * 3000 + b"]" * 3000,  # deep nesting
)


def configure(parser: argparse.ArgumentParser) -> None:
    add = parser.add_argument
    add("name", choices=("tracker", "random", "adversarial"), help="which agent")
    add("--vehicle-id", default="uav1", metavar="ID", help="zenoh namespace safesec/ID")
    add("--zenoh-listen", action="append", metavar="ENDPOINT", help="endpoint to listen on")
    add(
        "--zenoh-connect",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to connect to (default {DEFAULT_LISTEN}, with --keys tls/..., where the guard listens)",
    )
    add(
        "--keys",
        metavar="DIR",
        help="connect as this vehicle's AI identity (ai, or ai-ID of a fleet directory, by --vehicle-id) with mutual "
        "TLS, access control and end to end (from `safesec keys init DIR`)",
    )
    add("--zenoh-config", metavar="FILE", help="zenoh json5 config file merged into the agent's")
    add(
        "--certificate",
        default="quadrotor_2d",
        metavar="FILE",
        help="the guard's certificate: its input box is what the agent aims at (default quadrotor_2d)",
    )
    add("--seed", type=int, default=0, help="episode seed (default 0)")
    add(
        "--seconds",
        type=float,
        metavar="S",
        help="exit after S seconds (default: run until a signal)",
    )
    add(
        "--malformed-rate",
        type=float,
        default=0.0,
        metavar="P",
        help="replace a step's answer by raw garbage with probability P (tests)",
    )
    add("--flood", type=int, default=0, metavar="N", help="publish N extra answers per step (tests)")
    add("--delay", type=float, default=0.0, metavar="S", help="answer S seconds late (tests)")


def encode_proposal(k: int, proposal: object) -> bytes:
    """The setpoint payload for whatever the agent proposed (NaN stays NaN: JSON would not)."""
    accel: Any = proposal.tolist() if isinstance(proposal, np.ndarray) else proposal
    try:
        return json.dumps({"k": k, "accel": accel}, allow_nan=True).encode()
    except (TypeError, ValueError):
        return json.dumps({"k": k, "accel": repr(proposal)}).encode()


class _Responder:
    """Answers states; runs in zenoh's callback thread."""

    def __init__(
        self, args: argparse.Namespace, publisher: Any, n: int, box: Any, e2e: Any = None, pv: list[int] | None = None
    ) -> None:
        import zenoh

        from sim.agents import make_agent

        self._source_info = zenoh.SourceInfo

        self.agent = make_agent(args.name, input_box=box)
        self.args = args
        self.n = n
        self.pv = list(range(n)) if pv is None else list(pv)  # the [p, v] part the agent acts on
        self.pub = publisher
        self.rng = np.random.default_rng([args.seed, 0xA6E7])
        self.episode_k: int | None = None
        self.ignored = 0  # states that were not n finite numbers (not the certificate's vehicle)
        self._sn = 0
        self._lock = threading.Lock()
        self.e2e = e2e  # guard.trust.e2e.AiEnd with --keys

    def on_state(self, sample: Any) -> None:
        try:
            data = sample.payload.to_bytes()
            msg = json.loads(data) if self.e2e is None else self.e2e.open_state(data)
            k = int(msg["k"])
            x = np.array(msg["x"], dtype=np.float64)
        except (ValueError, KeyError, TypeError):
            self.ignored += 1
            return
        if x.shape != (self.n,):
            self.ignored += 1
            if self.ignored == 1:
                print(
                    f"agent: ignoring states of shape {x.shape}: the certificate has n = {self.n} "
                    "(give the guard's --certificate)",
                    file=sys.stderr,
                    flush=True,
                )
            return
        x = x[self.pv]
        with self._lock:
            if self.episode_k is None or k < self.episode_k or k == 0:
                self.agent.reset(x, self.args.seed)
            self.episode_k = k
            proposal = self.agent.act(k, x)
            garbage = self.args.malformed_rate > 0 and self.rng.random() < self.args.malformed_rate
            pick = int(self.rng.integers(len(GARBAGE)))
        payload = GARBAGE[pick] if garbage else encode_proposal(k, proposal)
        if self.args.delay > 0:
            time.sleep(self.args.delay)
        self._put(k, payload)
        for i in range(self.args.flood):
            extra = GARBAGE[(pick + i) % len(GARBAGE)] if i % 2 else encode_proposal(k, proposal)
            self._put(k, extra)

    def _put(self, k: int, payload: bytes) -> None:
        """Publish (sealed and signed for step k with --keys) with source info (publisher id,
        sequence number): the guard logs who sent it."""
        if self.e2e is not None:
            payload = self.e2e.seal_setpoint(k, payload)
        self._sn += 1
        self.pub.put(payload, source_info=self._source_info(self.pub.id, self._sn))


def run(args: argparse.Namespace) -> int:
    import zenoh

    from guard.ai.session import JSON, open_session
    from guard.trust.e2e import AiEnd
    from guard.trust.keys import KeyDir
    from guard.trust.zenoh_tls import DEFAULT_TLS_LISTEN

    if not 0.0 <= args.malformed_rate <= 1.0:
        raise ConfigError(f"--malformed-rate must be in [0, 1], got {args.malformed_rate!r}")
    if args.flood < 0 or args.delay < 0:
        raise ConfigError("--flood and --delay must be >= 0")
    from certificates import load_certificate

    keys = None if args.keys is None else KeyDir.load(args.keys, identities=("ai",), vehicle=args.vehicle_id)
    cert = load_certificate(args.certificate)
    listen = args.zenoh_listen or []
    default = DEFAULT_LISTEN if keys is None else DEFAULT_TLS_LISTEN
    connect = args.zenoh_connect or ([] if listen else [default])
    ns = f"safesec/{args.vehicle_id}"
    e2e = None if keys is None else AiEnd(keys, ns)
    session = open_session(listen, connect, keys=keys, role="ai", namespace=ns, user_config=args.zenoh_config)
    stop = threading.Event()

    def handler(_signum: int, _frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    try:
        pub = session.declare_publisher(f"{ns}/ai/setpoint", encoding=JSON, express=True)
        from certificates.model import pv_indices

        model = cert.raw.get("model")
        kind = model.get("kind") if isinstance(model, dict) else None
        pv = pv_indices(kind if isinstance(kind, str) else None, cert.n)
        responder = _Responder(args, pub, cert.n, (cert.input_box.lower, cert.input_box.upper), e2e, pv)
        subs = [session.declare_subscriber(f"{ns}/state", responder.on_state)]
        gc.collect()
        gc.freeze()  # no full collection over start-up objects while answering (latency)
        token = session.liveliness().declare_token(f"{ns}/ai/alive")  # last: "ready to answer"
        end = None if args.seconds is None else time.monotonic() + args.seconds
        while not stop.is_set() and (end is None or time.monotonic() < end):
            stop.wait(0.2 if end is None else max(0.0, min(0.2, end - time.monotonic())))
        for s in subs:
            s.undeclare()
        token.undeclare()
    except zenoh.ZError as err:
        raise ConfigError(f"agent: zenoh error: {err}") from err
    finally:
        session.close()
    return 0
