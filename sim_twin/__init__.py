"""oralscan.sim_twin — jaws, simulated scanner, coverage and metrics, the MuJoCo twin, rollouts."""
