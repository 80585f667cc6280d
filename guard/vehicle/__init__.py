"""The vehicle side: the MAVLink link (link) over its byte transports (transport), PX4's wire
conventions (px4), signing (signing), the timed send (sender and its worker processes, send_worker),
take-off (takeoff), the dead-man set-up read from the vehicle (deadman_setup) and the state schedule
(schedule)."""
