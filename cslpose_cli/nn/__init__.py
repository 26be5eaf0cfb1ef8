"""The pose networks (csl and the object-coordinate baselines): ``model`` (network), ``data``
(crops, augmentation), ``cache`` (the memory-mapped crop cache), ``losses``, ``trunk`` (the
pretrained start weights), ``train`` (the pose task of the training engine, :mod:`cslpose_cli.training`),
``validate`` (the held-out validation during training), ``run`` (loading a trained run for
inference). Used by the stages above it (infer, export, demo); uses geometry, bop, maps, config."""
