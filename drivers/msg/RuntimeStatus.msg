# State of the runtime service: published on <ns>/runtime/status (about 10 Hz) and returned
# by the <ns>/runtime/status query. fault_code uses SafetyEvent's RULE_* numbers (0 = no fault).
std_msgs/Header header

uint8 STATE_IDLE=0
uint8 STATE_APPROACH=1
uint8 STATE_SCANNING=2
uint8 STATE_DONE=3
uint8 STATE_FAULT=4
uint8 STATE_RETRACT=5
uint8 state

bool fault_latched
uint8 fault_code
string fault_text

uint32 step_index
uint8 termination               # PolicyStep.TERMINATION_* of the last scan
float32 coverage                # current coverage estimate, 0..1

uint64 control_ticks
uint64 control_overruns
uint64 commands_sent
uint64 joint_states_received
uint64 depth_frames_received
uint64 depth_frames_dropped
uint64 messages_rejected        # payloads that failed protocol validation
