"""Training of the EfficientLPT network."""
