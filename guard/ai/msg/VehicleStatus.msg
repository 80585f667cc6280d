# px4_msgs/msg/VehicleStatus, field list as in PX4-Autopilot v1.15 (msg/VehicleStatus.msg).
# Comments are safesec's; only the constants the guard uses are kept (constants do not enter the type hash).

uint64 timestamp # microseconds
uint64 armed_time # microseconds
uint64 takeoff_time # microseconds

uint8 arming_state
uint8 ARMING_STATE_DISARMED = 1
uint8 ARMING_STATE_ARMED = 2

uint8 latest_arming_reason
uint8 latest_disarming_reason

uint64 nav_state_timestamp
uint8 nav_state_user_intention
uint8 nav_state
uint8 NAVIGATION_STATE_AUTO_LOITER = 4
uint8 NAVIGATION_STATE_OFFBOARD = 14

uint8 executor_in_charge
uint32 valid_nav_states_mask
uint32 can_set_nav_states_mask

uint16 failure_detector_status
uint8 hil_state
uint8 vehicle_type
uint8 VEHICLE_TYPE_ROTARY_WING = 1

bool failsafe
bool failsafe_and_user_took_over
uint8 failsafe_defer_state
bool emergency_declared

bool gcs_connection_lost
uint8 gcs_connection_lost_counter
bool high_latency_data_link_lost

bool is_vtol
bool is_vtol_tailsitter
bool in_transition_mode
bool in_transition_to_fw

uint8 system_type
uint8 system_id
uint8 component_id

bool safety_button_available
bool safety_off

bool power_input_valid
bool usb_connected

bool open_drone_id_system_present
bool open_drone_id_system_healthy

bool parachute_system_present
bool parachute_system_healthy

bool avoidance_system_required
bool avoidance_system_valid

bool rc_calibration_in_progress
bool calibration_enabled

bool pre_flight_checks_pass
