"""Tasks: the environment spec, training and held-out expert sets of ``cfg.env``, and the pose
manifold of the motion task."""
