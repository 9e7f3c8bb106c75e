"""Panoptic segmentation and tracking metrics, as the official devkit computes them."""
