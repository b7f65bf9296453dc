"""Training: losses, train state and step, checkpoints, sharding, logging, the loop."""
