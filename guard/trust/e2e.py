"""End to end between a vehicle's guard and its AI, through any router: the state is encrypted to the
AI, the setpoint signed (and encrypted) by it. A router, or any identity but this vehicle's AI, sees
ciphertext and cannot make a setpoint the guard accepts, even with every ACL switched off.

Keys (:mod:`guard.trust.keys`): each endpoint certificate carries, signed by the CA, an X25519 and
an Ed25519 public key, whose private halves are derived from the identity's own private key. The
guard needs ``guard-<id>.key`` and the AI's public ``ai-<id>.pem``; the AI ``ai-<id>.key`` and
``guard-<id>.pem``.

A session (one per guard link, i.e. per guard run). The guard draws a random 16-byte session id
``sid`` and an ephemeral X25519 key; ``hello = sid || epk`` is signed with the guard's Ed25519
key. Both sides derive, with HKDF-SHA256 over X25519(ephemeral, AI) salted by ``sid`` and bound
to the namespace, one AES-256-GCM key per direction. The wire (JSON, within DESIGN.md's 4096-byte
payload limit; all binary fields base64)::

    <ns>/state        {"k": k, "e2e": {"v": 1, "sid", "epk", "hsig", "n", "c"}}
                      c = AES-GCM(k_state, n, {"k","t","x"} as JSON, aad = "state" | ns | sid | k)
    <ns>/ai/setpoint  {"k": k, "e2e": {"v": 1, "sid", "n", "c", "sig"}}
                      c = AES-GCM(k_setpoint, n, the plain setpoint payload, aad = "setpoint" | ns | sid | k)
                      sig = Ed25519_ai("safesec setpoint" | ns | sid | k | n | c)

Nonces ``n`` are 12 random bytes per message (an AI may answer one step several times). Replay:
the guard accepts a setpoint only for its own ``sid`` (another run's are ``wrong_session``) and
only for the step now open (the slot's k rules, :mod:`guard.ai.zenoh_link`), so a recorded
setpoint is never for a step that can still be answered. Fail closed: a setpoint without the
envelope is ``unsigned``, one whose signature or ciphertext does not check ``bad_signature``, each a
counted rejection; only the inner payload of a verified envelope reaches :func:`parse_setpoint`.
The AI accepts a state only under a ``hello`` its guard signed.
"""

from __future__ import annotations

import base64
import binascii
import json
import os
from dataclasses import dataclass
from typing import Any

from cryptography.exceptions import InvalidSignature, InvalidTag
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import x25519
from cryptography.hazmat.primitives.ciphers.aead import AESGCM
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

from guard.trust.keys import KeyDir

__all__ = ["AiEnd", "GuardEnd", "Opened"]

_VERSION = 1
_RAW = serialization.Encoding.Raw, serialization.PublicFormat.Raw


def _b64(b: bytes) -> str:
    return base64.b64encode(b).decode("ascii")


def _unb64(v: object, size: int | None = None) -> bytes:
    if not isinstance(v, str):
        raise ValueError("not base64 text")
    try:
        out = base64.b64decode(v.encode("ascii"), validate=True)
    except (binascii.Error, UnicodeEncodeError) as err:
        raise ValueError("bad base64") from err
    if size is not None and len(out) != size:
        raise ValueError("bad length")
    return out


def _derive(shared: bytes, sid: bytes, namespace: str) -> tuple[AESGCM, AESGCM]:
    okm = HKDF(hashes.SHA256(), 64, salt=sid, info=b"safesec e2e v1|" + namespace.encode()).derive(shared)
    return AESGCM(okm[:32]), AESGCM(okm[32:])


def _hello_msg(namespace: str, sid: bytes, epk: bytes) -> bytes:
    return b"safesec hello|" + namespace.encode() + b"|" + sid + epk


def _aad(what: str, namespace: str, sid: bytes, k: int) -> bytes:
    return f"{what}|{namespace}|".encode() + sid + f"|{k}".encode()


def _sig_msg(namespace: str, sid: bytes, k: int, nonce: bytes, ct: bytes) -> bytes:
    return b"safesec setpoint|" + namespace.encode() + b"|" + sid + f"|{k}|".encode() + nonce + ct


@dataclass(frozen=True)
class Opened:
    """What :meth:`GuardEnd.open_setpoint` made of one payload: the verified inner payload, or why not."""

    k: int | None
    inner: bytes | None
    reason: str  # "ok", "unsigned", "bad_signature", "wrong_session", "not_json", ...


class GuardEnd:
    """The guard's end for one vehicle: seals states, opens setpoints. One session per instance."""

    def __init__(self, keys: KeyDir, namespace: str) -> None:
        _x, self._sign = keys.e2e_own("guard")
        peer = keys.e2e_public("ai")
        self.ai_cn = peer.cn
        self._ai_verify = peer.ed25519
        self.ns = namespace
        self.sid = os.urandom(16)
        eph = x25519.X25519PrivateKey.generate()
        epk = eph.public_key().public_bytes(*_RAW)
        self._k_state, self._k_setpoint = _derive(eph.exchange(peer.x25519), self.sid, namespace)
        hsig = self._sign.sign(_hello_msg(namespace, self.sid, epk))
        self._hello = {"v": _VERSION, "sid": _b64(self.sid), "epk": _b64(epk), "hsig": _b64(hsig)}

    def seal_state(self, k: int, t: float, x: list[float]) -> bytes:
        nonce = os.urandom(12)
        plain = json.dumps({"k": k, "t": t, "x": x}).encode()
        ct = self._k_state.encrypt(nonce, plain, _aad("state", self.ns, self.sid, k))
        return json.dumps({"k": k, "e2e": {**self._hello, "n": _b64(nonce), "c": _b64(ct)}}).encode()

    def open_setpoint(self, payload: bytes) -> Opened:
        """Verify one setpoint envelope (size checked by the caller). Pure apart from AES; never raises."""
        try:
            obj = json.loads(payload)
        except (ValueError, RecursionError):
            return Opened(None, None, "not_json")
        if not isinstance(obj, dict):
            return Opened(None, None, "not_object")
        k = obj.get("k")
        if isinstance(k, bool) or not isinstance(k, int):
            return Opened(None, None, "bad_k")
        env = obj.get("e2e")
        if not isinstance(env, dict):
            return Opened(k, None, "unsigned")
        try:
            if env.get("v") != _VERSION:
                raise ValueError("version")
            sid = _unb64(env.get("sid"), 16)
            nonce = _unb64(env.get("n"), 12)
            ct = _unb64(env.get("c"))
            sig = _unb64(env.get("sig"), 64)
        except ValueError:
            return Opened(k, None, "bad_signature")
        if sid != self.sid:
            return Opened(k, None, "wrong_session")
        try:
            self._ai_verify.verify(sig, _sig_msg(self.ns, sid, k, nonce, ct))
            inner = self._k_setpoint.decrypt(nonce, ct, _aad("setpoint", self.ns, sid, k))
        except (InvalidSignature, InvalidTag):
            return Opened(k, None, "bad_signature")
        return Opened(k, inner, "ok")


class AiEnd:
    """The AI's end for one vehicle: opens states its guard sealed, seals setpoints for the newest session."""

    def __init__(self, keys: KeyDir, namespace: str) -> None:
        self._x, self._sign = keys.e2e_own("ai")
        self._guard_verify = keys.e2e_public("guard").ed25519
        self.ns = namespace
        self._sessions: dict[bytes, tuple[AESGCM, AESGCM]] = {}
        self.sid: bytes | None = None

    def _session(self, env: dict[str, Any]) -> tuple[bytes, AESGCM, AESGCM]:
        sid = _unb64(env.get("sid"), 16)
        keys = self._sessions.get(sid)
        if keys is None:
            epk = _unb64(env.get("epk"), 32)
            try:
                self._guard_verify.verify(_unb64(env.get("hsig"), 64), _hello_msg(self.ns, sid, epk))
            except InvalidSignature as err:
                raise ValueError("state not from this vehicle's guard") from err
            shared = self._x.exchange(x25519.X25519PublicKey.from_public_bytes(epk))
            keys = _derive(shared, sid, self.ns)
            if len(self._sessions) >= 4:  # a guard restarts now and then; keep a few
                self._sessions.pop(next(iter(self._sessions)))
            self._sessions[sid] = keys
        return sid, *keys

    def open_state(self, payload: bytes) -> dict[str, Any]:
        """The state ``{"k", "t", "x"}`` of a sealed payload; ValueError if it does not check."""
        try:
            obj = json.loads(payload)
            env = obj["e2e"]
            k = obj["k"]
            if isinstance(k, bool) or not isinstance(k, int) or not isinstance(env, dict) or env.get("v") != _VERSION:
                raise ValueError("not a sealed state")
            sid, k_state, _ = self._session(env)
            plain = k_state.decrypt(_unb64(env.get("n"), 12), _unb64(env.get("c")), _aad("state", self.ns, sid, k))
            state = json.loads(plain)
        except (KeyError, TypeError, InvalidTag, RecursionError) as err:
            raise ValueError(f"state does not open: {type(err).__name__}") from err
        if not isinstance(state, dict) or state.get("k") != k:
            raise ValueError("sealed state's k differs")
        self.sid = sid
        return state

    def seal_setpoint(self, k: int, inner: bytes) -> bytes:
        """The envelope of ``inner`` (the plain setpoint payload) for step ``k`` of the newest session."""
        if self.sid is None:
            raise ValueError("no state opened yet")
        _, k_setpoint = self._sessions[self.sid]
        nonce = os.urandom(12)
        ct = k_setpoint.encrypt(nonce, inner, _aad("setpoint", self.ns, self.sid, k))
        sig = self._sign.sign(_sig_msg(self.ns, self.sid, k, nonce, ct))
        env = {"v": _VERSION, "sid": _b64(self.sid), "n": _b64(nonce), "c": _b64(ct), "sig": _b64(sig)}
        return json.dumps({"k": k, "e2e": env}).encode()
