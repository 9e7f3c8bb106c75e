"""Inference backends of the infer stage: they turn a triplet's range image into a panoptic range image."""
