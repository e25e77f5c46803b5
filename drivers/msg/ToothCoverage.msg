# Per-tooth coverage scored by the twin's evaluator, on <ns>/twin/coverage (frame_id = world),
# after each decision step it scored. The operator view (oralscan-view) plots it and colours the
# reconstruction with it: each cloud point takes the coverage of the nearest tooth centroid.
std_msgs/Header header          # stamp = capture time of the depth frame of the scored step
uint32 step_index               # decision steps scored so far
uint8[] tooth_ids               # FDI numbers (11..48) of the jaw's teeth, ascending
float32[] coverage              # covered fraction of each tooth's reference surface, 0..1, same order
geometry_msgs/Point[] centroids # centroid of each tooth's reference surface in world, m, same order
float32 c_teeth                 # coverage of all tooth samples, 0..1
float32 c_adj_gum               # coverage of the tooth-adjacent gum samples, 0..1
float32 avg_coverage            # c_bar = (c_teeth + c_adj_gum) / 2
float32 tau_cov                 # coverage threshold tau_cov, m
