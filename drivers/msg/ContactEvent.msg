# A contact between two bodies reported by the twin on <ns>/twin/contact (frame_id = world).
std_msgs/Header header
string body_a                   # e.g. scanner
string body_b                   # e.g. jaw
geometry_msgs/Point position    # contact point, m
geometry_msgs/Vector3 normal    # unit contact normal from body_b towards body_a
float64 penetration             # m, >= 0
float64 force                   # normal force, N, >= 0
