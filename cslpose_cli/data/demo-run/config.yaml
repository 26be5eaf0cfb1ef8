out: runs/demo
data:
  dataset: data/demo
  split: train_synth
  objects: null
  models_info: ''
  image: auto
  min_visib_fract: 0.1
  crops_per_instance: 1
  workers: 1
  prefetch: 4
crop:
  input_size: 64
  scale_mean: 1.0
  scale_std: 0.2
  scale_min: 0.6
  shift_std: 0.1
augment:
  enabled: true
  contrast:
  - 0.75
  - 1.25
  per_channel_prob: 0.5
  noise_std: 10.24
  brightness: 25.6
model:
  widths:
  - 16
  - 32
  - 48
  - 64
  dense_layers:
  - 1
  - 1
  - 2
  - 2
  growth:
  - 8
  - 8
  - 16
  - 16
  decoder_widths:
  - 48
  - 32
  - 16
  decoder_layers:
  - 1
  - 1
  - 1
  decoder_growth:
  - 16
  - 8
  - 8
  decoders: shared
  coord_scale_mm: 0.0
loss:
  coord: l2
  seg_weight: 1.0
  coord_weight: 1.0
  nll_weight: 0.1
  depth_weight: 0.1
  nll_cap: 20.0
  info_eps: 0.0001
train:
  method: csl
  share_objects: true
  batch_size: 16
  lr: 0.001
  amsgrad: true
  unit: steps
  pretrain: 400.0
  finetune: 4600.0
  continuous_samples: 36
  seed: 0
  device: auto
  threads: 1
  log_every: 10
  checkpoint_every: 200
  deterministic: true
