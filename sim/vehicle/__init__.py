"""The loopback MAVLink vehicle (``safesec sim``): a SITL-free stand-in for a PX4 multicopter.

Pure core: :mod:`~sim.vehicle.dynamics` (exact-ZOH double integrator, (II.9)),
:mod:`~sim.vehicle.control` (PX4-like cascade, Hold), :mod:`~sim.vehicle.modes` (PX4 modes and
their transition table), :mod:`~sim.vehicle.setpoints` (SET_POSITION_TARGET_LOCAL_NED as PX4
parses it), :mod:`~sim.vehicle.streams` (stream rates), :mod:`~sim.vehicle.link` (seeded loss and
latency, MAVLink 2 signature checks) and :mod:`~sim.vehicle.core` (arming, modes, failsafe, time
steps). IO edge: :mod:`~sim.vehicle.vehicle` (the loop: clocks, lockstep, dispatch),
:mod:`~sim.vehicle.channels` (UDP or serial, one MAVLink channel per peer),
:mod:`~sim.vehicle.encoders` (the messages sent), :mod:`~sim.vehicle.commands` (commands,
parameters, missions),
:mod:`~sim.vehicle.truth` (``/sim/truth`` MCAP log), :mod:`~sim.vehicle.cli` (``safesec sim``).
"""
