"""Declarative inputs of lptpipe: stage defaults, model configurations, taxonomy, split lists.

This is a data package: the files beside this module are read through `lptpipe.config_files`.
"""
