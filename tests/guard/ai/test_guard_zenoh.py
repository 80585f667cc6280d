"""The guard's zenoh link: defensive payload parsing (properties) and real peer sessions on loopback
(multicast scouting off, explicit endpoints, a unique port per test)."""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from certificates.errors import LinkError
from guard.ai.session import CLIENT_RETRY, MAX_PAYLOAD, open_session, zenoh_config
from guard.ai.zenoh_link import AiLink, parse_setpoint
from tests.support.wait import wait_for

# --------------------------------------------------------------------------- parsing


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b'{"k": 3, "accel": [0.5, -1]}', "ok"),
        (b'{"k": 3, "accel": [0.5, -1], "extra": {"x": [1, 2]}}', "ok"),  # unknown fields ignored
        (b"\xff\xfe", "not_utf8"),
        (b"{", "not_json"),
        (b"", "not_json"),
        (b"[1, 2]", "not_object"),
        (b'"text"', "not_object"),
        (b'{"accel": [0, 0]}', "bad_k"),
        (b'{"k": true, "accel": [0, 0]}', "bad_k"),
        (b'{"k": 1.0, "accel": [0, 0]}', "bad_k"),
        (b'{"k": "1", "accel": [0, 0]}', "bad_k"),
        (b'{"k": 1}', "bad_accel"),
        (b'{"k": 1, "accel": null}', "bad_accel"),
        (b'{"k": 1, "accel": "0,0"}', "bad_accel"),
        (b'{"k": 1, "accel": {"n": 0, "e": 0}}', "bad_accel"),
        (b'{"k": 1, "accel": [true, 0]}', "bad_accel"),
        (b'{"k": 1, "accel": ["0", 0]}', "bad_accel"),
        (b'{"k": 1, "accel": [0]}', "wrong_length"),
        (b'{"k": 1, "accel": [0, 0, 0]}', "wrong_length"),
        (b'{"k": 1, "accel": []}', "wrong_length"),
        (b'{"k": 1, "accel": [NaN, 0]}', "non_finite"),
        (b'{"k": 1, "accel": [Infinity, 0]}', "non_finite"),
        (b'{"k": 1, "accel": [-Infinity, 0]}', "non_finite"),
        (b'{"k": 1, "accel": [1e999, 0]}', "non_finite"),
        (b'{"k": 1, "accel": [' + b"9" * 400 + b", 0]}", "non_finite"),  # int too big for a float
        (b"[" * 5000, "oversized"),
        (b"[" * 2000 + b"]" * 2000, "not_json"),  # deep nesting within the size limit
        (b'{"k": 1, "accel": [0, 0], "pad": "' + b"x" * MAX_PAYLOAD + b'"}', "oversized"),
    ],
)
def test_parse_setpoint_table(payload: bytes, reason: str) -> None:
    assert parse_setpoint(payload).reason == reason


def test_parse_setpoint_values() -> None:
    st_ = parse_setpoint(b'{"k": 7, "accel": [1, -0.25]}')
    assert st_.k == 7 and st_.accel == (1.0, -0.25)
    assert all(isinstance(v, float) for v in st_.accel)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=6000))
def test_parse_never_raises_on_bytes(data: bytes) -> None:
    out = parse_setpoint(data)
    assert out.reason == "ok" or out.accel is None


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=10),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=5), c, max_size=4),
    max_leaves=20,
)


@settings(max_examples=300, deadline=None)
@given(k=json_values, accel=json_values, extra=json_values)
def test_parse_accepts_exactly_two_finite_numbers(k: object, accel: object, extra: object) -> None:
    payload = json.dumps({"k": k, "accel": accel, "x": extra}).encode()
    out = parse_setpoint(payload)
    valid_k = isinstance(k, int) and not isinstance(k, bool)
    valid_a = (
        isinstance(accel, list)
        and len(accel) == 2
        and all(isinstance(v, int | float) and not isinstance(v, bool) for v in accel)
        and all(abs(float(v)) < float("inf") for v in accel)  # type: ignore[arg-type]
    )
    if len(payload) > MAX_PAYLOAD:
        assert out.reason == "oversized"
    else:
        assert (out.reason == "ok") == (valid_k and valid_a)
    if out.reason == "ok":
        assert out.accel is not None and out.k == k


# --------------------------------------------------------------------------- real sessions


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])



@pytest.fixture
def pair() -> Iterator[tuple[AiLink, zenoh.Session, zenoh.Publisher]]:
    """The guard's AiLink listening on a fresh port, and an 'AI' session connected to it."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    link = AiLink.open("t1", [ep], [])
    ai = open_session([], [ep])
    pub = ai.declare_publisher("safesec/t1/ai/setpoint")
    assert wait_for(lambda: pub.matching_status), "AI publisher never matched the guard"
    yield link, ai, pub
    pub.undeclare()
    ai.close()
    link.close()


def test_config_is_peer_without_multicast() -> None:
    cfg = zenoh_config(["tcp/127.0.0.1:1"], [])
    assert json.loads(cfg.get_json("mode")) == "peer"
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:1"]


def test_a_client_retries_its_connection_quickly_and_a_users_retry_wins(tmp_path: Path) -> None:
    cfg = zenoh_config([], ["tcp/127.0.0.1:1"])
    assert json.loads(cfg.get_json("mode")) == "client"
    assert json.loads(cfg.get_json("connect/retry")) == CLIENT_RETRY
    assert CLIENT_RETRY["period_init_ms"] <= 100 and CLIENT_RETRY["period_max_ms"] <= 1000
    f = tmp_path / "z.json5"
    f.write_text("{ connect: { retry: { period_init_ms: 500, period_max_ms: 500, period_increase_factor: 1.0 } } }")
    own = json.loads(zenoh_config([], ["tcp/127.0.0.1:1"], user_config=str(f)).get_json("connect/retry"))
    assert own["period_init_ms"] == 500 and own["period_max_ms"] == 500
    assert json.loads(zenoh_config(["tcp/127.0.0.1:1"], []).get_json("connect/retry")) is None  # a peer: zenoh's


def test_valid_setpoint_for_the_open_step(
    pair: tuple[AiLink, zenoh.Session, zenoh.Publisher],
) -> None:
    link, _ai, pub = pair
    link.open_step(5)
    pub.put(json.dumps({"k": 5, "accel": [0.5, -0.5]}))
    prop = link.wait_setpoint(5, time.monotonic() + 5.0)
    assert prop.reason == "ok" and prop.accel == (0.5, -0.5) and prop.arrival is not None
    pub.put(json.dumps({"k": 5, "accel": [1.0, 1.0]}))  # after the step closed
    pub.put(json.dumps({"k": 4, "accel": [1.0, 1.0]}))  # an old step
    pub.put(json.dumps({"k": 9, "accel": [1.0, 1.0]}))  # not the step (no step open)
    assert wait_for(lambda: sum(link.fault_counts().values()) == 3)
    assert link.fault_counts() == {"flood": 1, "late": 1, "wrong_k": 1}


def test_silent_ai_times_out_at_the_deadline(
    pair: tuple[AiLink, zenoh.Session, zenoh.Publisher],
) -> None:
    link, _ai, _pub = pair
    link.open_step(0)
    t0 = time.monotonic()
    prop = link.wait_setpoint(0, t0 + 0.2)
    assert prop.reason == "silent" and prop.accel is None
    assert time.monotonic() - t0 >= 0.2


def test_malformed_payloads_are_counted_and_never_applied(
    pair: tuple[AiLink, zenoh.Session, zenoh.Publisher],
) -> None:
    link, _ai, pub = pair
    link.open_step(2)
    bad = [b"\xff", b"{", b"[]", b'{"k": 2, "accel": [NaN, 0]}', b'{"k": 2, "accel": [0]}',
           b'{"k": 2, "accel": [0, 0], "p": "' + b"x" * 5000 + b'"}']  # fmt: skip
    for p in bad:
        pub.put(p)
    assert wait_for(lambda: sum(link.fault_counts().values()) == len(bad))
    prop = link.wait_setpoint(2, time.monotonic() + 0.05)
    assert prop.accel is None and prop.reason == "malformed:oversized"
    assert link.fault_counts() == {
        "not_utf8": 1, "not_json": 1, "not_object": 1, "non_finite": 1, "wrong_length": 1,
        "oversized": 1,
    }  # fmt: skip


def test_flooding_keeps_only_the_newest_valid_setpoint(
    pair: tuple[AiLink, zenoh.Session, zenoh.Publisher],
) -> None:
    link, _ai, pub = pair
    link.open_step(1)
    n = 500
    for i in range(n):
        pub.put(json.dumps({"k": 1, "accel": [i / n, 0.0]}))
        pub.put(b"garbage")
    assert wait_for(lambda: link.fault_counts().get("not_json", 0) == n, 10.0)
    prop = link.wait_setpoint(1, time.monotonic() + 1.0)
    assert prop.reason == "ok" and prop.accel == ((n - 1) / n, 0.0)
    for _ in range(50):  # after the guard took its value
        pub.put(json.dumps({"k": 1, "accel": [0.0, 0.0]}))
    assert wait_for(lambda: link.fault_counts().get("flood", 0) == 50)
    assert link.fault_counts()["superseded"] == n - 1


def test_liveliness_lost_means_ai_gone(pair: tuple[AiLink, zenoh.Session, zenoh.Publisher]) -> None:
    link, ai, pub = pair
    assert link.alive and not link.has_token  # an AI without a token is not required
    token = ai.liveliness().declare_token("safesec/t1/ai/alive")
    assert wait_for(lambda: link.has_token)
    assert any("alive" in text for _, text in link.pop_events())
    token.undeclare()
    assert wait_for(lambda: not link.alive)
    assert [lvl for lvl, _ in link.pop_events()] == ["error"]
    link.open_step(3)
    pub.put(json.dumps({"k": 3, "accel": [0.0, 0.0]}))  # a zombie's setpoint is not applied
    t0 = time.monotonic()
    prop = link.wait_setpoint(3, t0 + 2.0)
    assert prop.reason == "ai_gone" and prop.accel is None and time.monotonic() - t0 < 1.0


def test_state_decision_and_status(pair: tuple[AiLink, zenoh.Session, zenoh.Publisher]) -> None:
    link, ai, _pub = pair
    got: list[tuple[str, dict[str, object]]] = []
    lock = threading.Lock()

    def on(sample: zenoh.Sample) -> None:
        with lock:
            got.append((str(sample.key_expr), json.loads(sample.payload.to_bytes())))

    subs = [ai.declare_subscriber("safesec/t1/state", on),
            ai.declare_subscriber("safesec/t1/guard/decision", on)]  # fmt: skip

    def both() -> bool:
        link.publish_state(4, 0.4, [1.0, 2.0, 3.0, 4.0])
        link.publish_decision({"k": 4, "verdict": "accepted"})
        time.sleep(0.05)
        with lock:
            return {k for k, _ in got} == {"safesec/t1/state", "safesec/t1/guard/decision"}

    assert wait_for(both)
    with lock:
        state = next(m for k, m in got if k.endswith("/state"))
    assert state == {"k": 4, "t": 0.4, "x": [1.0, 2.0, 3.0, 4.0]}
    link.set_status({"mode": "engaged", "step": 4, "certificate_sha256": "ab"})
    replies = list(ai.get("safesec/t1/guard/status", timeout=5.0))
    assert len(replies) == 1 and replies[0].ok is not None
    assert json.loads(replies[0].ok.payload.to_bytes())["mode"] == "engaged"
    for s in subs:
        s.undeclare()


def test_port_in_use_is_a_one_line_link_error() -> None:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    first = open_session([ep], [])
    try:
        with pytest.raises(LinkError) as err:
            open_session([ep], [])
        assert "\n" not in str(err.value)
    finally:
        first.close()


def test_a_3_axis_setpoint_has_exactly_three_numbers() -> None:
    from guard.ai.zenoh_link import parse_setpoint as parse

    ok = parse(b'{"k": 4, "accel": [0.5, -1.0, 0.25]}', 3)
    assert ok.reason == "ok" and ok.accel == (0.5, -1.0, 0.25)
    assert parse(b'{"k": 4, "accel": [0.5, -1.0]}', 3).reason == "wrong_length"
    assert parse(b'{"k": 4, "accel": [0.5, -1.0, 0.25, 0.0]}', 3).reason == "wrong_length"
    assert parse(b'{"k": 4, "accel": [0.5, -1.0, 0.25]}').reason == "wrong_length"  # a planar guard
    assert parse(b'{"k": 4, "accel": [0.5, -1.0, NaN]}', 3).reason == "non_finite"
