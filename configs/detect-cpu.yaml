# The detector preset for a 2-core CPU: `cslpose train configs/detect-cpu.yaml --dataset D --minutes 30`.
# A dense one-level detector (FCOS-like: per-cell categories, which are also the visible masks, box
# distances, centre-ness) trained from scratch on a render-gt split; `cslpose detect` runs it,
# `cslpose infer --detector` uses it.
# Every key is listed; docs/detect.md explains the choices and docs/results/detect.md the figures.
task: detect                 # marks this file as a detector config (cslpose train reads it as one)
out: runs/detector           # run folder (--out overrides)
data:
  dataset: ""                # BOP dataset root (--dataset overrides); the split needs scene_gt_info.json + mask_visib/
  split: train_synth         # training split
  objects: null              # object ids to detect; null = every object of the split
  image: auto                # rgb/ when the scene has it, else gray/ (the detector sees grey images)
  min_visib_fract: 0.1       # instances at least this visible are objects to find (BOP's target rule)
  workers: 0                 # loader processes (0 = a loading thread: best on 2 cores)
  prefetch: 4                # batches each loader process prepares ahead (workers > 0)
model:
  input_width: 256           # images are resized to this width (400x300 -> 256x192 with padding; 640x480 -> 256x192); 160: 2x the steps, lower AP at 30 min
  encoder: trunk             # trunk: the pose networks' encoder from the pretrained trunk (2x the AP50 of own at 6 min); own: widths, blocks
  widths: [16, 24, 48, 96, 128]  # encoder own: channels at 1/2, 1/4, 1/8, 1/16, 1/32
  blocks: [0, 1, 2, 2, 1]    # encoder own: residual blocks per level
  decoder_width: 48          # top-down decoder channels (1/32 -> 1/4)
  head_width: 32             # channels of each head's 3x3 conv
  freeze_levels: 2           # encoder levels (finest first) kept as the trunk's (weights, BatchNorm statistics): 1.6x the steps, higher AP at 30 min
augment:                     # light: at 30 minutes more augmentation measured worse (docs/results/detect.md)
  enabled: true              # photometric and zoom augmentation on/off
  scale: [0.9, 1.1]          # zoom about a random centre
  contrast: [0.8, 1.2]       # contrast factor
  brightness: 15.0           # brightness offset U(-b, b), 0..255 scale
  gamma: [0.9, 1.1]          # gamma
  noise_std: 3.0             # Gaussian noise sigma
  blur_prob: 0.0             # probability of a Gaussian blur, sigma U(0.5, 1.5) px
loss:
  cls_weight: 1.0            # sigmoid focal loss of the per-cell categories
  box_weight: 1.0            # GIoU loss of the boxes of object cells
  ctr_weight: 1.0            # BCE of the centre-ness of object cells
  category_weight: 0.0       # softmax cross-entropy among the categories on object cells (0 = off)
train:
  batch_size: 8              # images per step
  steps: 3000                # steps when minutes is 0
  minutes: 0                 # > 0: train for about this long (--minutes overrides; kept on --resume)
  lr: 0.01                   # AdamW learning rate after the warm-up (0.005: as good at 160 px, docs/results/detect.md)
  lr_schedule: cosine        # cosine decay to lr_final from decay_start on
  lr_final: 0.00002          # the last step's lr of the cosine decay
  warmup_steps: 200          # linear warm-up steps
  decay_start: 0.3           # fraction of the steps before the decay starts
  weight_decay: 0.0001       # AdamW weight decay
  init: scratch              # start weights: scratch (model.encoder's), or a detector run / checkpoint.pt to go on from
  precision: auto            # bf16 where the CPU/GPU has it natively, else fp32
  seed: 0                    # seeds the weights, the sample order and the augmentation
  device: auto               # CUDA when present
  threads: 0                 # torch threads (0 = torch's default: all cores)
  log_every: 10              # steps between metrics lines
  checkpoint_every: 250      # steps between checkpoints
  deterministic: true        # deterministic cuDNN kernels (reproducible on a GPU; a little slower)
  compile: auto              # torch.compile of the training step: true, false or auto (= on CUDA only; docs/train.md)
val:
  every: 1000                # steps between held-out COCO AP validations (0 = none)
  split: ""                  # validation split; empty = the last images of each training scene
  holdout: 0.05              # with split empty: the fraction of images held out of training
  images: 100                # at most this many validation images
