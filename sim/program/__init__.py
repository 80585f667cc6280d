"""The programs that drive the guard: the ``safesec`` command line and what only it runs.

This is the top layer (``certificates`` < ``guard`` < ``sim.vehicle``, ``sim.agents`` < here):
:mod:`~sim.program.cli` dispatches every subcommand; :mod:`~sim.program.campaign` (Table I),
:mod:`~sim.program.demo` (sim + guard + AI as processes), :mod:`~sim.program.bench` and
:mod:`~sim.program.bench_e2e` (performance), :mod:`~sim.program.passthrough` (the unguarded relay
of ``demo --no-guard``). Nothing below imports this package.
"""
