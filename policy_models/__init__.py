"""oralscan.policy_models — actor-critic network, ONNX export, training, baselines, evaluation."""
