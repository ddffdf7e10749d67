"""What a run reads and writes besides its logs: the task of ``cfg.env`` (environment spec,
training and held-out expert sets), the motion task's pose manifold file, and checkpoints."""
