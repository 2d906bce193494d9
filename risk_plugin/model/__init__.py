"""The DPM, its checkpoints, MC-dropout uncertainty and the shipped model."""
