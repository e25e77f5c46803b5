# Status of the FR3 driver (or the twin's arm), published on <ns>/arm/status.
std_msgs/Header header

# libfranka RobotMode
uint8 MODE_OTHER=0
uint8 MODE_IDLE=1
uint8 MODE_MOVE=2
uint8 MODE_GUIDING=3
uint8 MODE_REFLEX=4
uint8 MODE_USER_STOPPED=5
uint8 MODE_AUTOMATIC_ERROR_RECOVERY=6
uint8 robot_mode

string[] active_errors          # names of the libfranka error flags that are set, e.g. joint_velocity_violation
bool fault_latched              # commands are refused until the arm/recover query succeeds
string fault_text
float32 control_command_success_rate   # libfranka RobotState, 0..1
uint64 commands_received
uint64 commands_rejected
uint64 commands_foreign         # of the rejected: sent by another publisher than the commander
string commander                # Zenoh source id ("<zid>/<eid>") of the publisher followed; "" before the first command

# Contact sensing (libfranka RobotState, lower-case names). O: robot base frame, K: stiffness
# frame (the flange unless set otherwise). Wrench = (Fx, Fy, Fz) N, (Mx, My, Mz) N m, acting on
# the robot. The twin fills them from MuJoCo's robot-jaw contact forces.
float64[7] tau_j                # measured link-side joint torques, N m (RobotState.tau_J)
float64[7] tau_ext_hat_filtered # estimated external joint torques, N m (RobotState.tau_ext_hat_filtered)
float64[6] o_f_ext_hat_k        # estimated external wrench on K, in O (RobotState.O_F_ext_hat_K)
float64[6] k_f_ext_hat_k        # the same wrench in K (RobotState.K_F_ext_hat_K)
