"""The EfficientLPT network in plain PyTorch.

Composition (one concept per file, parts joined by constructor arguments):
- config.py: ModelConfig, every size and constant; manifests/models/<name>.toml holds the named ones.
- normalisation.py: per-channel range-image statistics, kept with a checkpoint.
- preprocess.py: native range image / labels <-> network input size (the one path of training and inference).
- targets.py: TrainingTarget (semantic channels, thing boxes, labels, masks) from a panoptic image.
- efficientlpt.py: EfficientLPT = dense part (dense.py: PCM + EfficientNet, REN, range-aware FPN, semantic head)
  + RPN (rpn.py) + Hybrid Task Cascade with semantic feedback (htc.py) + panoptic fusion (fusion.py);
  build_efficientlpt(config, normalisation).
- checkpoint.py: safetensors checkpoints with the config and normalisation in their metadata.
The infer stage's backend that runs a checkpoint is lptpipe/inference/model_backend.py; a training sample is
built by lptpipe/training/sample.py.
"""
