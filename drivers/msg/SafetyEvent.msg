# A safety supervisor decision on <ns>/runtime/safety_event.
std_msgs/Header header

uint8 RULE_NONE=0
uint8 RULE_JOINT_LIMIT=1
uint8 RULE_JOINT_VELOCITY=2
uint8 RULE_TCP_SPEED=3
uint8 RULE_WORKSPACE=4
uint8 RULE_DISTANCE=5           # distance from the dental centre beyond d_out
uint8 RULE_STALE_JOINT_STATE=6
uint8 RULE_STALE_DEPTH=7
uint8 RULE_LIVELINESS_LOST=8
uint8 RULE_BAD_ACTION=9         # non-finite or out-of-range policy output
uint8 RULE_CONTACT=10
uint8 RULE_ESTOP=11
uint8 RULE_DRIVER_FAULT=12
uint8 RULE_PROTOCOL=13          # malformed bus message
uint8 RULE_FOREIGN_COMMAND=14   # another publisher on joint_command (reported by the arm driver)
uint8 RULE_CLEARANCE=15         # the clearance shield held a motion (value: clearance m, limit: the configured one)

uint8 REACTION_NONE=0
uint8 REACTION_HOLD=1
uint8 REACTION_BRAKE=2
uint8 REACTION_FAULT=3
uint8 REACTION_REJECT=4

uint8 rule
string rule_name                # the supervisor's rule name (oralscan.runtime.safety.Rule), e.g. tcp_speed
uint8 reaction
string detail                   # human-readable, names the value and the limit
float64 value                   # offending value in SI units (0 when not applicable)
float64 limit                   # the limit it was checked against (0 when not applicable)
