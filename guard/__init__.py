"""The guard: the pure Safe-Sec-visor core (Supervisor, opacity checks) and, in submodules, the IO
that wires it between an AI (zenoh) and a vehicle (MAVLink).

    from certificates import load_certificate
    from guard import Supervisor
    sup = Supervisor(load_certificate("quadrotor_2d"))
    xhat0 = sup.reset(x0)
    d = sup.step(x, u_ai)      # d.verdict, d.u, d.uhat, d.barrier, d.barrier_o
"""

from certificates.errors import CertificateError, ConfigError, LinkError, LogError, SafesecError
from guard.decide.supervisor import EPS_B, VERDICTS, Decision, Supervisor, WitnessPolicy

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
