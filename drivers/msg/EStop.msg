# Emergency stop request on <ns>/runtime/estop. engaged = true brakes at once and latches a fault;
# engaged = false only releases the e-stop input, the fault still needs an explicit reset.
std_msgs/Header header
bool engaged
string source                   # who sent it, e.g. ctl, pendant, twin
string reason
