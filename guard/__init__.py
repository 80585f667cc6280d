"""The guard: the Safe-Sec-visor core and the IO that wires it between an AI and a vehicle.

    from certificates import load_certificate
    from guard import Supervisor
    sup = Supervisor(load_certificate("quadrotor_2d"))
    xhat0 = sup.reset(x0)
    d = sup.step(x, u_ai)      # d.verdict, d.u, d.uhat, d.barrier, d.barrier_o

Rooms, lowest first; a room imports only rooms below it (tests/program/test_layers.py):

    ports    the values that cross boundaries (Proposal, StateSample, Applied, Event, ...) and the
             protocol of each link
    decide   the pure core, no IO and no clock: Supervisor (Algorithm 1) and its OP, opacity checks,
             robust levels, the dead-man check, axis layouts, timing, the engaged step (GuardCore)
    trust    the key directory and zenoh's TLS and access control
    vehicle  MAVLink: link, transports, PX4 conventions, signing, the timed send, take-off
    ai       the AI transports (JSON over zenoh, ROS 2) on one base
    log      step and event records, the MCAP writer and readers, the record chain, replay, audit
    view     Foxglove: scene, schemas, live server, layout
    run      the guard process, its configuration and the command line

One setpoint's path, each stage handing its result to the next (guard.run.process orchestrates):
the AI link turns a payload into a :class:`guard.ports.Proposal` (ai); the engaged step decides on
it (decide: GuardCore.step -> Supervisor.step, with the dead-man gate and the OP inside it); the
vehicle link packs and signs the chosen input (vehicle.link.pack_setpoint); a send worker writes the
packet at its instant (vehicle.sender -> vehicle.send_worker); the step record is then written
(log) and its public part published (ai).
"""

from typing import TYPE_CHECKING, Any

from certificates.errors import CertificateError, ConfigError, LinkError, LogError, SafesecError

if TYPE_CHECKING:
    from guard.decide.supervisor import EPS_B, VERDICTS, Decision, Supervisor, WitnessPolicy

#: Imported on first use (PEP 562): a program that needs only a room of the guard (the sim reads
#: the axis layouts) does not pay for the Supervisor's OP and its OSQP and scipy (0.4 s here).
_SUPERVISOR_NAMES = ("EPS_B", "VERDICTS", "Decision", "Supervisor", "WitnessPolicy")


def __getattr__(name: str) -> Any:
    if name in _SUPERVISOR_NAMES:
        from guard.decide import supervisor

        return getattr(supervisor, name)
    raise AttributeError(f"module 'guard' has no attribute {name!r}")

__all__ = [
    "EPS_B",
    "VERDICTS",
    "CertificateError",
    "ConfigError",
    "Decision",
    "LinkError",
    "LogError",
    "SafesecError",
    "Supervisor",
    "WitnessPolicy",
]
