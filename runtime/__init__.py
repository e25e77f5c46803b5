"""oralscan.runtime — the deployment runtime: kinematics, trajectory limiting, memory, policy, safety, service."""
