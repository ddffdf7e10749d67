"""The algorithm: networks, pure losses, expert sampling, the model registry and the learner
state with its update (discriminator step, then the joint policy + encoder step)."""
