"""The EfficientLPT network in plain PyTorch."""
