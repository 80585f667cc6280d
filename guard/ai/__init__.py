"""The AI side: the transports that carry states out and proposals in (zenoh_link for the JSON
contract, ros2_link for a ROS 2 node) on one shared base (base), over sessions opened by session."""
