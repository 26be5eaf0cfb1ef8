# cslpose train configs/demo.yaml -- the networks `cslpose demo` ships: the cpu preset (configs/cpu.yaml, its
# recipe measured in docs/results/recipe.md) for the six built-in objects, one network per object, started from
# the shipped pretrained trunk (train.init: trunk, docs/results/trunk.md). The shipped networks: 6,000 rendered
# images, one training of 80 minutes, two networks side by side (one thread each) on a 2-core CPU with native
# bf16 (docs/results/demo.md; scripts/ship_demo_run.py copies the run into the package). `cslpose demo --train`
# retrains it; by hand:
#   cslpose models builtin data/demo && cslpose render-gt data/demo/models --out data/demo -n 6000 --size 400x300 --distance 450-850
#   cslpose encode data/demo --split train_synth && cslpose train configs/demo.yaml --minutes 80
# Any key can be overridden on the command line: --set train.batch_size=8 --set data.objects=[1,2]

out: runs/demo                    # run folder: config.yaml, run.json, NAME/checkpoint.pt, NAME/metrics.jsonl, NAME/curves.png

data:
  dataset: data/demo              # BOP dataset root (holds SPLIT/); relative to the current folder
  split: train_synth              # split folder with rgb/ (or gray/), scene_*.json and the csl/ + obj_coords/ maps
  objects: null                   # object ids to train, e.g. [1, 2]; null = every object in the split
  models_info: ""                 # models_info.json for the symmetries; "" = read them from the csl/ maps' headers
  image: auto                     # auto (rgb/ if present, else gray/), rgb or gray
  min_visib_fract: 0.3            # use instances whose visible fraction is above this
  negatives: 0                    # per-object networks: fraction of crops centred on other objects (targets: own part only)
  crops_per_instance: 1           # crops per instance per epoch (the paper used 10)
  crop_variants: 8                # fixed random crops per instance, used in turn (0 = a fresh crop every time)
  cache: true                     # cut the variants once into DATASET/cslpose-cache (memory-mapped; reused by later runs)
  cache_dir: ""                   # where caches live; "" = DATASET/cslpose-cache
  workers: 0                      # DataLoader worker processes; 0 = batches prepared in a thread of the trainer
                                  # (from the cache that is faster here than a worker process)
  prefetch: 4                     # batches each loader process prepares ahead (workers > 0; with 0, a thread keeps 2 ready)

crop:
  input_size: 64                  # network input side in pixels (multiple of 16); outputs are half of it
  box: visib                      # centre crops on the visible box (what a detector sees) or the amodal one (obj)
  scale_mean: 1.0                 # crop side = s * max(w, h) of the box, s ~ max(N(mean, std), min)
  scale_std: 0.2
  scale_min: 0.6
  shift_std: 0.1                  # crop centre jitter per axis ~ N(0, shift_std * side)

augment:
  enabled: true                   # photometric augmentation of every training crop (drawn afresh each time)
  contrast: [0.75, 1.25]          # contrast factor ~ U(lo, hi) about the crop's mean
  per_channel_prob: 0.5           # probability of drawing one contrast factor per colour channel
  noise_std: 10.24                # additive Gaussian noise sigma (0..255 scale)
  brightness: 25.6                # brightness offset ~ U(-b, b) (0..255 scale)

model:
  widths: [32, 64, 96, 128]       # channels of the strided conv of each encoder level (1/2, 1/4, 1/8, 1/16)
  dense_layers: [1, 1, 2, 2]      # dense layers (1x1 then 3x3 conv, concatenated) per encoder level
  growth: [16, 16, 32, 32]        # channels each dense layer adds, per encoder level
  decoder_widths: [96, 64, 32]    # channels after each 2x upsampling (1/8, 1/4, 1/2 = output)
  decoder_layers: [1, 1, 1]       # dense layers per decoder level (after concatenating the skip)
  decoder_growth: [32, 16, 16]    # growth per decoder level
  decoders: shared                # separate = one decoder per head (as the authors); shared = one trunk (cheaper)
  coord_scale_mm: 0               # mm per unit of the coordinate outputs; 0 = the object's radius from the data
  norm: batch                     # normalisation after every conv: batch, group or none
  activation: relu                # relu (He init) or selu (LeCun init, as the authors)
  output_init: 0.01               # initial scale of the seg/coordinate output layers (1 = full: per-pixel noise at step 0)
  coords: false                   # give the network each pixel's crop position (CoordConv) at its input and outputs
  context: add                    # global context of the whole crop: none, add (at the bottleneck) or film
                                  # (gain and offset of the decoder output per channel)
  shared_outputs: false           # with share_objects: one 1x1 output layer for all objects instead of a slice each

loss:
  coord: l1                       # l1 (absolute, as the toy study) or l2 (squared error, as the authors' 6-DoF code)
  seg_weight: 1.0                 # weight of the segmentation BCE
  coord_weight: 1.0               # weight of star + dash (csl) or of the object points (baselines)
  nll_weight: 0.1                 # weight of the reprojection NLL (phase 2)
  depth_weight: 0.1               # weight of the depth NLL (phase 2; 0 leaves the depth head untrained)
  nll_cap: 20.0                   # per-pixel cap of each NLL (nats), so gross outliers do not dominate
  info_eps: 0.0001                # eps added to the information (Omega + eps I, omega + eps)

train:
  method: csl                     # csl, or a baseline on plain object points: plain, pmos, imos
  share_objects: auto             # auto: one network per object (as the paper) or one shared by all, whichever
                                  # measured better for the objects and --minutes (docs/train.md); false = per
                                  # object (with --minutes the objects share the time), true = shared
  parallel_networks: auto         # one network per object: how many train at once, each in a process with its
                                  # share of the threads (auto: one per thread on a CPU; 1 = one after another)
  init: trunk                     # start weights: trunk (the pretrained trunk shipped with cslpose: fits these
                                  # widths), scratch (random) or a PATH (trunk folder, run folder, checkpoint.pt); docs/train.md
  batch_size: 16                  # images per step and per process (torchrun: x the number of processes)
  lr: 0.003                       # Adam learning rate (after the warm-up)
  lr_schedule: cosine             # constant, or cosine: decay from lr to lr_final from decay_start on
  lr_final: 0.00003               # lr of the last step (cosine only)
  warmup_steps: 200               # linear lr warm-up
  decay_start: 0.5                # the cosine decay starts after this fraction of the steps (hold before it)
  amsgrad: true                   # Adam's amsgrad variant (as the authors)
  minutes: 60                     # train this long (steps fixed from the measured speed); or --minutes N
  unit: steps                     # unit of pretrain and finetune: epochs or steps
  pretrain: 4000                  # phase 1: segmentation + coordinates (with minutes: the phases' ratio)
  finetune: 6000                  # phase 2: + the uncertainty NLLs
  continuous_samples: 36          # angles sampling a continuous symmetry for the pmos/imos minimum
  precision: auto                 # auto: bf16 autocast where the CPU (AVX512-BF16/AMX) or GPU has it, else fp32
  seed: 0                         # seed of initialisation, crops and augmentation
  device: auto                    # auto (CUDA when present), cpu, cuda or cuda:N
  threads: 0                      # torch CPU threads per process (0 = torch's default: every core)
  log_every: 10                   # steps between lines of metrics.jsonl
  checkpoint_every: 500           # steps between checkpoints (and one at the end)
  deterministic: true             # deterministic cuDNN kernels (reproducible on a GPU; a little slower)
  compile: auto                   # torch.compile of the training step: true, false or auto (= on CUDA only; docs/train.md)

val:
  every: 1000                     # steps between held-out validations (also at step 0 and the end); 0 = none
  split: ""                       # split to validate on (encoded like data.split); "" = held-out images of data.split
  holdout: 0.1                    # with split "": the last 10 % of each scene's images are held out of training
  instances: 300                  # validation instances (a fixed, seeded subset)
  jitter: 0.05                    # GT visible boxes jittered as `cslpose gt-detections --jitter`
  pose: true                      # also estimate poses and score AR_MSSD, AR_MSPD (needs DATASET/models)
