"""Dataset readers (nuScenes v1.0 layout) and the synthetic Panoptic nuScenes world."""
