out: /work/exp/demo/run6k
data:
  dataset: /work/exp/demo/data6k
  split: train_synth
  objects:
  - 1
  - 2
  - 3
  - 4
  - 5
  - 6
  models_info: ''
  image: auto
  min_visib_fract: 0.3
  negatives: 0.0
  crops_per_instance: 1
  crop_variants: 8
  cache: true
  cache_dir: ''
  workers: 0
  prefetch: 4
crop:
  input_size: 64
  box: visib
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
  - 32
  - 64
  - 96
  - 128
  dense_layers:
  - 1
  - 1
  - 2
  - 2
  growth:
  - 16
  - 16
  - 32
  - 32
  decoder_widths:
  - 96
  - 64
  - 32
  decoder_layers:
  - 1
  - 1
  - 1
  decoder_growth:
  - 32
  - 16
  - 16
  decoders: shared
  coord_scale_mm: 0.0
  norm: batch
  activation: relu
  output_init: 0.01
  coords: false
  context: add
  shared_outputs: false
loss:
  coord: l1
  seg_weight: 1.0
  coord_weight: 1.0
  nll_weight: 0.1
  depth_weight: 0.1
  nll_cap: 20.0
  info_eps: 0.0001
train:
  batch_size: 16
  lr: 0.003
  lr_schedule: cosine
  lr_final: 3.0e-05
  warmup_steps: 200
  decay_start: 0.5
  minutes: 80.0
  precision: auto
  seed: 0
  device: auto
  threads: 0
  log_every: 10
  checkpoint_every: 500
  deterministic: true
  compile: auto
  method: csl
  share_objects: false
  parallel_networks: auto
  init: trunk
  amsgrad: true
  unit: steps
  pretrain: 4000.0
  finetune: 6000.0
  continuous_samples: 36
val:
  every: 1000
  split: ''
  holdout: 0.1
  instances: 300
  jitter: 0.05
  pose: true
