"""lptpipe: EfficientLPT LiDAR panoptic tracking as an offline batch pipeline over nuScenes sequences."""

__version__ = "0.1.0"
