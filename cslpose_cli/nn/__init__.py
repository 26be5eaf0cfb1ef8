"""The csl network and its training (floor 3): ``model`` (network), ``data`` (crops, augmentation),
``losses`` (csl and the object-coordinate baselines), ``train`` (loop, checkpoints, DDP), ``run``
(loading a trained run for inference)."""
