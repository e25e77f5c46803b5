"""oralscan.policy_models.baselines — the paper's scripted planners behind the Policy interface."""
