"""The ``safesec`` command line: one program, one subcommand per job (DESIGN.md, "Command line").

Each subcommand lives in its own module exposing ``configure(parser)`` and ``run(args) -> int``
(or ``configure_<cmd>`` / ``cmd_<cmd>`` where one module serves several commands). The modules
are imported explicitly, and only when their subcommand runs (so ``safesec cert show`` does not
pay for zenoh or MAVLink imports); nothing is loaded by name. Bad arguments and bad files end in
one line on stderr and exit code 2; a :class:`SafesecError` raised by a subcommand is printed the
same way, and a file that cannot be opened in one line with exit code 1.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from types import ModuleType
from typing import NoReturn

from certificates.errors import SafesecError

__all__ = ["SUBCOMMANDS", "OneLineParser", "main"]

EXIT_USAGE = 2


def _campaign() -> ModuleType:
    from sim.program import campaign

    return campaign


def _sim() -> ModuleType:
    from sim.vehicle import cli

    return cli


def _guard() -> ModuleType:
    from guard.run import cli

    return cli


def _agent() -> ModuleType:
    from sim.agents import cli

    return cli


def _demo() -> ModuleType:
    from sim.program import demo

    return demo


def _log_cmd() -> ModuleType:
    from guard.run import log_cmd

    return log_cmd


def _cert() -> ModuleType:
    from certificates import cli

    return cli


def _intruder() -> ModuleType:
    from sim.program import intruder

    return intruder


def _bench() -> ModuleType:
    from sim.program import bench

    return bench


def _keys() -> ModuleType:
    from guard.run import keys_cmd

    return keys_cmd


def _router() -> ModuleType:
    from sim.program import router

    return router


def _status() -> ModuleType:
    from sim.program import status

    return status


#: name -> (module loader, one-line help)
SUBCOMMANDS: dict[str, tuple[Callable[[], ModuleType], str]] = {
    "campaign": (_campaign, "reproduce the paper's case study (Table I) in-process"),
    "sim": (_sim, "run the loopback MAVLink vehicle (a SITL-free PX4 stand-in)"),
    "guard": (_guard, "run the guard between an AI (zenoh) and the vehicle (MAVLink)"),
    "agent": (_agent, "run an AI stand-in publishing setpoints over zenoh"),
    "demo": (_demo, "vehicle, guard and a neural-network AI together in one command"),
    "replay": (_log_cmd, "re-run the Supervisor over an MCAP log and report differences"),
    "audit": (_log_cmd, "check safety and opacity of an MCAP log"),
    "cert": (_cert, "certificates: verify | synth | show"),
    "bench": (_bench, "measure Supervisor and end-to-end latency"),
    "intruder": (_intruder, "passive eavesdropper on the GCS telemetry: Theorem 3.6 live"),
    "keys": (_keys, "keys init DIR: a CA, the guard/ai/observer/router identities and mavlink.key"),
    "router": (_router, "run a zenoh router relaying between guards, AIs and observers"),
    "status": (_status, "list every guard on the zenoh network (safesec/*/guard/status)"),
}


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr, exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def _top_parser() -> OneLineParser:
    lines = "\n".join(f"  {name:<9} {text}" for name, (_, text) in SUBCOMMANDS.items())
    return OneLineParser(
        prog="safesec",
        description="Safe-Sec-visor guard for AI-flown PX4 multicopters.",
        epilog=f"subcommands:\n{lines}\n\nRun 'safesec COMMAND --help' for a command's flags.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )


def main(argv: Sequence[str] | None = None) -> int:
    args_in = list(sys.argv[1:] if argv is None else argv)
    top = _top_parser()
    top.add_argument("--version", action="version", version="safesec 0.1.0")
    if not args_in or args_in[0] in ("-h", "--help", "--version"):
        top.add_argument("command", nargs="?", help=argparse.SUPPRESS)
        top.parse_args(args_in)
        top.print_help()
        return 0 if args_in else EXIT_USAGE
    name, rest = args_in[0], args_in[1:]
    if name not in SUBCOMMANDS:
        top.error(f"unknown command {name!r} (choose from {', '.join(SUBCOMMANDS)})")
    load, text = SUBCOMMANDS[name]
    module = load()
    parser = OneLineParser(prog=f"safesec {name}", description=text)
    # A module serving several commands (replay + audit) names them configure_<cmd> / cmd_<cmd>.
    configure = getattr(module, f"configure_{name}", None) or module.configure
    run = getattr(module, f"cmd_{name}", None) or module.run
    configure(parser)
    args = parser.parse_args(rest)
    try:
        return int(run(args) or 0)
    except SafesecError as err:
        print(f"safesec {name}: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as err:
        if err.filename is None:  # not a file the user named: a fault to see whole
            raise
        print(f"safesec {name}: error: {err.filename}: {err.strerror or err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
