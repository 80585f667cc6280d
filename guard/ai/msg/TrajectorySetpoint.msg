# px4_msgs/msg/TrajectorySetpoint, field list as in PX4-Autopilot v1.15 (msg/TrajectorySetpoint.msg).
# Comments are safesec's. NaN in a component: that component is not commanded.
# The guard accepts acceleration[0:2] only; position and velocity must be NaN.

uint64 timestamp # microseconds

float32[3] position # m, NED
float32[3] velocity # m/s, NED
float32[3] acceleration # m/s^2, NED
float32[3] jerk # m/s^3, NED

float32 yaw # rad
float32 yawspeed # rad/s
