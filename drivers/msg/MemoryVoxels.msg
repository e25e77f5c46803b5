# The runtime's tri-state memory as sets of voxels, on <ns>/runtime/memory_voxels (frame_id =
# world), published by the perception worker at most recording.memory_voxels_rate_hz (and at the
# scan's last step). The grid is axis-aligned in world: voxel (i, j, k) spans
# origin + [i, i+1)·voxel_size on x (same for y, z); its flat index is (i·ny + j)·nz + k.
# occupied: voxels holding >= 1 accumulated point. frontier: unknown voxels with a free
# 6-neighbour (the boundary of the explored free space; runtime/view_scene.py memory_voxel_indices).
# Both index lists are strictly ascending and disjoint; the free voxels are not listed.
std_msgs/Header header          # stamp = capture time of the newest depth frame in the memory
uint32 step_index               # decision steps taken so far
geometry_msgs/Point origin      # world position of the grid's minimum corner, m
float64 voxel_size              # voxel edge length, m (> 0)
uint32[3] shape                 # nx, ny, nz voxel counts (each >= 1)
uint32[] occupied               # flat indices of the occupied voxels, ascending
uint32[] frontier               # flat indices of the frontier voxels, ascending
