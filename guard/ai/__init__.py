"""The AI side: the transports that carry states out and proposals in (zenoh_link, ros2_link) on one
shared base."""
