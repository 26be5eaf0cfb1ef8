# cslpose train configs/paper.yaml -- csl as the paper: 112 px crops, outputs at 56 px, one network per
# object (~10 M parameters, five separate decoders), 2 + 10 epochs of 10 crops per instance. Meant for a GPU;
# torchrun --nproc_per_node N $(which cslpose) train configs/paper.yaml trains on N GPUs.
#   cslpose models builtin data/models && cslpose render-gt data/models --out data/builtin
#   cslpose encode data/builtin --split train_synth && cslpose train configs/paper.yaml
# Any key can be overridden on the command line: --set train.batch_size=8 --set data.objects=[1,2]

out: runs/paper-csl               # run folder: config.yaml, run.json, NAME/checkpoint.pt, NAME/metrics.jsonl

data:
  dataset: data/builtin           # BOP dataset root (holds SPLIT/); relative to the current folder
  split: train_synth              # split folder with rgb/ (or gray/), scene_*.json and the csl/ + obj_coords/ maps
  objects: null                   # object ids to train, e.g. [1, 2]; null = every object in the split
  models_info: ""                 # models_info.json for the symmetries; "" = read them from the csl/ maps' headers
  image: auto                     # auto (rgb/ if present, else gray/), rgb or gray
  min_visib_fract: 0.1            # use instances whose visible fraction is above this
  negatives: 0                    # per-object networks: fraction of crops centred on other objects (targets: own part only)
  crops_per_instance: 10          # crops per instance per epoch (the paper used 10)
  crop_variants: 0                # fixed random crops per instance, used in turn (0 = a fresh crop every time)
  cache: false                    # cut the variants once into a memory-mapped cache (needs crop_variants > 0)
  cache_dir: ""                   # where caches live; "" = DATASET/cslpose-cache
  workers: 8                      # DataLoader worker processes (0 = load in the training process)
  prefetch: 4                     # batches each loader process prepares ahead (workers > 0; with 0, a thread keeps 2 ready)

crop:
  input_size: 112                 # network input side in pixels (multiple of 16); outputs are half of it
  box: obj                        # centre crops on the amodal box (as the authors) or the visible one (visib)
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
  widths: [64, 128, 192, 256]     # channels of the strided conv of each encoder level (1/2, 1/4, 1/8, 1/16)
  dense_layers: [2, 3, 4, 4]      # dense layers (1x1 then 3x3 conv, concatenated) per encoder level
  growth: [16, 32, 48, 64]        # channels each dense layer adds, per encoder level
  decoder_widths: [192, 128, 64]  # channels after each 2x upsampling (1/8, 1/4, 1/2 = output)
  decoder_layers: [2, 2, 2]       # dense layers per decoder level (after concatenating the skip)
  decoder_growth: [48, 32, 16]    # growth per decoder level
  decoders: separate              # separate = one decoder per head (as the authors); shared = one trunk (cheaper)
  coord_scale_mm: 0               # mm per unit of the coordinate outputs; 0 = the object's radius from the data
  norm: none                      # normalisation after every conv: none (as the authors), batch or group
  activation: selu                # selu (LeCun init, as the authors) or relu (He init)
  output_init: 1.0                # initial scale of the seg/coordinate output layers (configs/cpu.yaml: 0.01)
  coords: false                   # give the network each pixel's crop position (CoordConv) at its input and outputs
  context: none                   # global context of the whole crop: none, add (at the bottleneck) or film
                                  # (gain and offset of the decoder output per channel)
  shared_outputs: false           # with share_objects: one 1x1 output layer for all objects instead of a slice each

loss:
  coord: l2                       # l2 (squared error, as the authors' 6-DoF code) or l1 (absolute, as the toy study)
  seg_weight: 1.0                 # weight of the segmentation BCE
  coord_weight: 1.0               # weight of star + dash (csl) or of the object points (baselines)
  nll_weight: 0.1                 # weight of the reprojection NLL (phase 2)
  depth_weight: 0.1               # weight of the depth NLL (phase 2; 0 leaves the depth head untrained)
  nll_cap: 20.0                   # per-pixel cap of each NLL (nats), so gross outliers do not dominate
  info_eps: 0.0001                # eps added to the information (Omega + eps I, omega + eps)

train:
  method: csl                     # csl, or a baseline on plain object points: plain, pmos, imos
  share_objects: false            # false = one network per object (as the paper); true = one for all objects
  parallel_networks: 1            # one network per object: how many train at once, each in a process with its
                                  # share of the threads (auto: one per thread on a CPU; 1 = one after another)
  init: scratch                   # start weights: scratch, trunk (the shipped pretrained trunk: its widths are
                                  # configs/cpu.yaml's, not these) or a trunk/run folder or checkpoint.pt
  batch_size: 16                  # images per step and per process (torchrun: x the number of processes)
  lr: 0.0001                      # Adam learning rate
  lr_schedule: constant           # constant, or cosine: decay from lr to lr_final over all steps
  lr_final: 0.0                   # lr of the last step (cosine only)
  warmup_steps: 0                 # linear lr warm-up
  decay_start: 0.0                # the cosine decay starts after this fraction of the steps
  amsgrad: true                   # Adam's amsgrad variant (as the authors)
  unit: epochs                    # unit of pretrain and finetune: epochs or steps
  pretrain: 2                     # phase 1: segmentation + coordinates (paper: 2 epochs)
  finetune: 10                    # phase 2: + the uncertainty NLLs (paper: 10 epochs)
  minutes: 0                      # > 0: train this long (steps fixed from the measured speed); or --minutes N
  continuous_samples: 36          # angles sampling a continuous symmetry for the pmos/imos minimum
  precision: auto                 # auto: bf16 autocast where the GPU (or CPU) has it, else fp32; or fp32, bf16
  seed: 0                         # seed of initialisation, crops and augmentation
  device: auto                    # auto (CUDA when present), cpu, cuda or cuda:N
  threads: 0                      # torch CPU threads per process; 0 = torch's default (cores / processes under torchrun)
  log_every: 10                   # steps between lines of metrics.jsonl
  checkpoint_every: 1000          # steps between checkpoints (and one at the end)
  deterministic: true             # deterministic cuDNN kernels (reproducible on a GPU; a little slower)
  compile: auto                   # torch.compile of the training step: true, false or auto (= on CUDA only; docs/train.md)

val:
  every: 5000                     # steps between held-out validations (also at step 0 and the end); 0 = none
  split: ""                       # split to validate on (encoded like data.split); "" = held-out images of data.split
  holdout: 0.05                   # with split "": the last 5 % of each scene's images are held out of training
  instances: 500                  # validation instances (a fixed, seeded subset)
  jitter: 0.05                    # GT visible boxes jittered as `cslpose gt-detections --jitter`
  pose: true                      # also estimate poses and score AR_MSSD, AR_MSPD (needs DATASET/models)
