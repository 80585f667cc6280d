"""Many Supervisors of one setup, built without deriving the setup again for each.

:func:`guard.decide.robust.make_supervisor` derives a Supervisor's acceptance levels (for the
certificate's mismatch budget that includes verifying the certificate, about half a second). A
campaign needs one Supervisor per run of a chunk, all with the same setup: :func:`supervisor_maker`
calls ``make_supervisor`` once per setup in a process and then builds each further Supervisor with
the very arguments ``make_supervisor`` passed (the same levels, dead-man gate and estimate error),
so every one is what ``make_supervisor`` would have built.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import lru_cache
from typing import Any

from certificates import load_certificate
from certificates.format import Certificate
from guard.decide.deadman import DeadmanCheck
from guard.decide.robust import make_supervisor
from guard.decide.supervisor import Supervisor

__all__ = ["cached_certificate", "supervisor_maker"]


@lru_cache(maxsize=4)
def cached_certificate(name: str) -> Certificate:
    """``load_certificate(name)``, once per process (the campaign's chunks share it)."""
    return load_certificate(name)

_CACHE: dict[tuple[Any, ...], tuple[Certificate, DeadmanCheck | None, dict[str, Any]]] = {}
_CACHE_MAX = 16


def _key(cert: Certificate, policy: str, bound: Sequence[float] | str | None,
         deadman: DeadmanCheck | None) -> tuple[Any, ...]:
    b = bound if bound is None or isinstance(bound, str) else tuple(float(x) for x in bound)
    return (id(cert), policy, b, id(deadman))


def supervisor_maker(cert: Certificate, policy: str, bound: Sequence[float] | str | None = None,
                     deadman: DeadmanCheck | None = None) -> Callable[[], Supervisor]:
    """A function returning a new Supervisor of this setup at each call (module docstring). The
    setup is cached per process by the identity of ``cert`` and ``deadman`` (the cache holds them,
    so an identity is never reused while cached)."""
    key = _key(cert, policy, bound, deadman)
    hit = _CACHE.get(key)
    first: list[Supervisor] = []
    if hit is None or hit[0] is not cert or hit[1] is not deadman:
        setup = make_supervisor(cert, policy, bound, deadman)  # type: ignore[arg-type]
        lv, sup = setup.levels, setup.sup
        kw: dict[str, Any] = {  # the levels the Supervisor was built at, read back from it
            "c1_check": float(sup.c1_check),
            "c2_check": float(sup.c2_check),
            "deadman": deadman,
            "estimate_e": None if lv is None or lv.estimate_e is None else lv.estimate_e.tolist(),
        }
        if len(_CACHE) >= _CACHE_MAX:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = (cert, deadman, kw)
        first.append(setup.sup)
    else:
        kw = hit[2]

    def make() -> Supervisor:
        if first:
            return first.pop()
        sup = Supervisor(cert, policy, **kw)  # type: ignore[arg-type]
        if (sup.c1_check, sup.c2_check) != (kw["c1_check"], kw["c2_check"]):  # pragma: no cover - a guard
            return make_supervisor(cert, policy, bound, deadman).sup  # type: ignore[arg-type]
        return sup

    return make
