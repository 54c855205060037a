"""Per-env hyper-parameters of the registered algorithms (YAML files, RL-Zoo style)."""
