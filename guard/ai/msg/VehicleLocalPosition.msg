# px4_msgs/msg/VehicleLocalPosition, field list as in PX4-Autopilot v1.15 (msg/VehicleLocalPosition.msg).
# Comments are safesec's. The guard fills the plane (x, y, vx, vy) from the step's state.

uint64 timestamp # microseconds
uint64 timestamp_sample # microseconds

bool xy_valid
bool z_valid
bool v_xy_valid
bool v_z_valid

float32 x # m, north
float32 y # m, east
float32 z # m, down

float32[2] delta_xy
uint8 xy_reset_counter
float32 delta_z
uint8 z_reset_counter

float32 vx # m/s
float32 vy # m/s
float32 vz # m/s
float32 z_deriv # m/s

float32[2] delta_vxy
uint8 vxy_reset_counter
float32 delta_vz
uint8 vz_reset_counter

float32 ax # m/s^2
float32 ay # m/s^2
float32 az # m/s^2

float32 heading # rad
float32 heading_var
float32 unaided_heading
float32 delta_heading
uint8 heading_reset_counter
bool heading_good_for_control

float32 tilt_var

bool xy_global
bool z_global
uint64 ref_timestamp
float64 ref_lat
float64 ref_lon
float32 ref_alt

float32 dist_bottom
float32 dist_bottom_var
bool dist_bottom_valid
uint8 dist_bottom_sensor_bitfield
uint8 DIST_BOTTOM_SENSOR_NONE = 0
uint8 DIST_BOTTOM_SENSOR_RANGE = 1
uint8 DIST_BOTTOM_SENSOR_FLOW = 2

float32 eph
float32 epv
float32 evh
float32 evv

bool dead_reckoning

float32 vxy_max
float32 vz_max
float32 hagl_min
float32 hagl_max
