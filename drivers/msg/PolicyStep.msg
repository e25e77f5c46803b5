# One perception-policy decision, recorded on <ns>/runtime/policy_step (frame_id = world).
std_msgs/Header header          # stamp = capture time of the depth frame the decision used

uint8 TERMINATION_NONE=0
uint8 TERMINATION_SUCCESS=1
uint8 TERMINATION_HORIZON=2
uint8 TERMINATION_FAR=3
uint8 TERMINATION_STOPPED=4
uint8 TERMINATION_FAULT=5

uint32 step_index
float32[6] raw_action           # unscaled policy output as produced (may be non-finite: that is recorded, then rejected)
float32[6] scaled_action        # (dx, dy, dz m, drx, dry, drz rad) after scaling and clamping
geometry_msgs/Pose target_pose  # TCP target in world after workspace clamping
bool action_rejected            # true when the safety supervisor refused the action
uint8 termination
float32 coverage                # coverage estimate after this step, 0..1
