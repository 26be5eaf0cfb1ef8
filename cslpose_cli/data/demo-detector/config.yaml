task: detect
out: /work/exp/det/run90
data:
  dataset: /work/exp/det/DET
  split: train_det
  objects: null
  image: auto
  min_visib_fract: 0.1
  workers: 0
  prefetch: 4
model:
  input_width: 256
  encoder: trunk
  widths:
  - 16
  - 24
  - 48
  - 96
  - 128
  blocks:
  - 0
  - 1
  - 2
  - 2
  - 1
  decoder_width: 48
  head_width: 32
  freeze_levels: 2
augment:
  enabled: true
  scale:
  - 0.9
  - 1.1
  contrast:
  - 0.8
  - 1.2
  brightness: 15.0
  gamma:
  - 0.9
  - 1.1
  noise_std: 3.0
  blur_prob: 0.0
loss:
  cls_weight: 1.0
  box_weight: 1.0
  ctr_weight: 1.0
  category_weight: 0.0
train:
  batch_size: 8
  lr: 0.01
  lr_schedule: cosine
  lr_final: 2.0e-05
  warmup_steps: 200
  decay_start: 0.3
  minutes: 90.0
  precision: auto
  seed: 0
  device: auto
  threads: 1
  log_every: 10
  checkpoint_every: 250
  deterministic: true
  compile: auto
  steps: 3000
  weight_decay: 0.0001
val:
  every: 1000
  split: ''
  holdout: 0.05
  images: 100
