"""The csl network: a DenseNet-like encoder/decoder with skip connections.

Every convolution is followed by ``model.norm`` (none, batch or group normalisation) and
``model.activation`` (SELU with LeCun-normal init, as the authors; or ReLU with He-normal init).
The 1 x 1 output convolutions start at ``model.output_init`` times that scale (0.01: near-constant
outputs at step 0 instead of per-pixel noise of about one object radius).

Input: ``image (B, 1, S, S)`` float32, a normalised grayscale crop (see ``crops.normalise``), S a
multiple of 16. Outputs at half resolution ``(B, C, S/2, S/2)``, one tensor per head:

* ``seg`` (1): segmentation logit of the instance (sigmoid -> probability);
* ``star`` (3) and ``dash`` (3) for csl, or ``xyz`` (3) for the object-coordinate baselines: mm
  (the network's linear output times the per-object ``coord_scale`` in mm);
* ``w`` (4): W, row-major 2 x 2, with the pixel information Omega = W^T W (1/px^2) of the
  reprojection residual in ORIGINAL-image pixels;
* ``depth_w`` (1): s with the depth information omega = s^2 (1/mm^2) of the depth residual.

With several objects in one network (``share_objects``) every head has one slice per object and
``obj_index (B,)`` picks it: the trunk is shared, the last 1 x 1 convolution is per object.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from ..config import ModelConfig

CSL_HEADS = {"seg": 1, "star": 3, "dash": 3, "w": 4, "depth_w": 1}
BASELINE_HEADS = {"seg": 1, "xyz": 3, "w": 4, "depth_w": 1}
COORD_HEADS = ("star", "dash", "xyz")


def heads_for(method: str) -> dict[str, int]:
    """Head name -> channels for a training method (csl, plain, pmos, imos)."""
    return dict(CSL_HEADS if method == "csl" else BASELINE_HEADS)


def _init_weights_(module: nn.Module, gain: float) -> None:
    """Normal weights with std = gain / sqrt(fan_in): LeCun-normal (gain 1), the initialisation SELU's
    self-normalisation assumes, or He-normal (gain sqrt 2) for ReLU; zero biases. For a transposed
    conv the fan-in is in_channels * (k / stride)^2."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            fan_in = m.in_channels // m.groups * m.kernel_size[0] * m.kernel_size[1]
        elif isinstance(m, nn.ConvTranspose2d):
            fan_in = m.in_channels * max(1, m.kernel_size[0] // m.stride[0]) * max(1, m.kernel_size[1] // m.stride[1])
        else:
            continue
        nn.init.normal_(m.weight, 0.0, gain / math.sqrt(fan_in))
        if m.bias is not None:
            nn.init.zeros_(m.bias)


def _norm_act(cfg: ModelConfig, c: int) -> list[nn.Module]:
    """The normalisation (if any) and activation that follow a convolution with ``c`` outputs."""
    layers: list[nn.Module] = []
    if cfg.norm == "batch":
        layers.append(nn.BatchNorm2d(c))
    elif cfg.norm == "group":
        layers.append(nn.GroupNorm(math.gcd(c, 8), c))
    layers.append(nn.SELU() if cfg.activation == "selu" else nn.ReLU(inplace=True))
    return layers


def _conv(cfg: ModelConfig, c_in: int, c_out: int, k: int, stride: int = 1) -> nn.Sequential:
    conv = nn.Conv2d(c_in, c_out, k, stride=stride, padding=k // 2, bias=cfg.norm == "none")
    return nn.Sequential(conv, *_norm_act(cfg, c_out))


class DenseBlock(nn.Module):
    """``layers`` dense layers (1 x 1 bottleneck to 4 g, then 3 x 3 to g), each concatenated to its
    input: (B, c, H, W) -> (B, c + layers * g, H, W)."""

    def __init__(self, cfg: ModelConfig, c_in: int, layers: int, growth: int):
        super().__init__()
        self.layers = nn.ModuleList()
        c = c_in
        for _ in range(layers):
            self.layers.append(nn.Sequential(_conv(cfg, c, 4 * growth, 1), _conv(cfg, 4 * growth, growth, 3)))
            c += growth
        self.out_channels = c

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.layers:
            x = torch.cat([x, layer(x)], dim=1)
        return x


class Encoder(nn.Module):
    """Four levels, each a strided conv (5 x 5 first, then 3 x 3) and a dense block: features at
    1/2, 1/4, 1/8 and 1/16 of the input."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.levels = nn.ModuleList()
        self.channels: list[int] = []
        c = 3 if cfg.coords else 1
        for i, (w, n, g) in enumerate(zip(cfg.widths, cfg.dense_layers, cfg.growth)):
            block = DenseBlock(cfg, w, n, g)
            self.levels.append(nn.Sequential(_conv(cfg, c, w, 5 if i == 0 else 3, stride=2), block))
            c = block.out_channels
            self.channels.append(c)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        feats = []
        for level in self.levels:
            x = level(x)
            feats.append(x)
        return feats


class Decoder(nn.Module):
    """Three levels: 2 x 2 transposed conv (x2 up), concatenation with the encoder feature of the
    same size (the horizontal connection), dense block. 1/16 -> 1/2 of the input."""

    def __init__(self, cfg: ModelConfig, enc_channels: list[int]):
        super().__init__()
        self.ups = nn.ModuleList()
        self.blocks = nn.ModuleList()
        c = enc_channels[-1]
        for d, (w, n, g) in enumerate(zip(cfg.decoder_widths, cfg.decoder_layers, cfg.decoder_growth)):
            up = nn.ConvTranspose2d(c, w, 2, stride=2, bias=cfg.norm == "none")
            self.ups.append(nn.Sequential(up, *_norm_act(cfg, w)))
            block = DenseBlock(cfg, w + enc_channels[2 - d], n, g)
            self.blocks.append(block)
            c = block.out_channels
        self.out_channels = c

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        x = feats[-1]
        for d, (up, block) in enumerate(zip(self.ups, self.blocks)):
            x = block(torch.cat([up(x), feats[2 - d]], dim=1))
        return x


def _coord_grid(x: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) -> (B, 2, H, W): the crop position of every pixel, x then y, in -1..1."""
    B, _, H, W = x.shape
    ys = torch.linspace(-1.0, 1.0, H, device=x.device, dtype=x.dtype)
    xs = torch.linspace(-1.0, 1.0, W, device=x.device, dtype=x.dtype)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx, gy]).unsqueeze(0).expand(B, 2, H, W).contiguous(memory_format=torch.channels_last)


class CslNet(nn.Module):
    """Encoder, one decoder per head (``decoders: separate``, as the authors) or one shared decoder,
    and a linear 1 x 1 output per head (and per object when ``n_objects > 1``, unless
    ``shared_outputs``: then one for all objects, whose coordinates are still scaled per object).

    coord_scale_mm: (n_objects,) mm per output unit of the coordinate heads.
    """

    def __init__(self, cfg: ModelConfig, heads: dict[str, int], n_objects: int = 1,
                 coord_scale_mm: list[float] | None = None):
        super().__init__()
        self.heads = dict(heads)
        self.n_objects = int(n_objects)
        self.n_slices = 1 if cfg.shared_outputs else self.n_objects  # output slices: one per object, or one for all
        self.cfg_context = cfg.context
        self.encoder = Encoder(cfg)
        names = list(self.heads)
        if cfg.decoders == "separate":
            self.decoders = nn.ModuleDict({h: Decoder(cfg, self.encoder.channels) for h in names})
        else:
            self.decoders = nn.ModuleDict({"shared": Decoder(cfg, self.encoder.channels)})
        self.outputs = nn.ModuleDict()
        self.coords = cfg.coords
        for h in names:
            dec = self.decoders[h] if h in self.decoders else self.decoders["shared"]
            self.outputs[h] = nn.Conv2d(dec.out_channels + (2 if cfg.coords else 0), self.heads[h] * self.n_slices, 1)
        # Global context (the object's rotation is a property of the whole crop): the mean of the
        # deepest features through two 1 x 1 convs, added back at the bottleneck ("add"), or giving
        # a per-channel gain and offset of every decoder's output features ("film": a linear map of
        # the local features that depends on the whole crop, as star = rotation(n theta) . local).
        c = self.encoder.channels[-1]
        self.context = None
        if cfg.context != "none":
            out_c = c if cfg.context == "add" else 2 * sum(d.out_channels for d in self.decoders.values())
            self.context = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Conv2d(c, c, 1), nn.ReLU(inplace=True),
                                         nn.Conv2d(c, out_c, 1))
        _init_weights_(self, 1.0 if cfg.activation == "selu" else math.sqrt(2.0))
        with torch.no_grad():
            if self.context is not None:  # start as no context at all
                nn.init.zeros_(self.context[-1].weight)
            for h in names:
                if h in COORD_HEADS or h == "seg":
                    self.outputs[h].weight.mul_(cfg.output_init)
            # Start the uncertainty heads at a broad, valid information, W = 0.1 I (sigma 10 px) and
            # s = 0.02 (sigma 50 mm), so that the residuals of a pretrained star head lie under the
            # per-pixel NLL cap (a capped pixel gives no gradient).
            for h, bias in (("w", [0.1, 0.0, 0.0, 0.1]), ("depth_w", [0.02])):
                if h in self.outputs:
                    self.outputs[h].weight.mul_(0.01)
                    self.outputs[h].bias.copy_(torch.tensor(bias * self.n_slices))
        scale = torch.as_tensor(coord_scale_mm if coord_scale_mm is not None else [100.0] * self.n_objects,
                                dtype=torch.float32)
        if scale.shape != (self.n_objects,):
            raise ValueError(f"coord_scale_mm must have {self.n_objects} entries")  # programming error
        self.register_buffer("coord_scale_mm", scale)

    def forward(self, image: torch.Tensor, obj_index: torch.Tensor | None = None,
                heads: list[str] | None = None) -> dict[str, torch.Tensor]:
        """image (B, 1, S, S) float32; obj_index (B,) int64 into the network's objects (None = 0);
        heads: the heads to compute (None = all) -> {head: (B, C_head, S/2, S/2)} (coordinates in mm)."""
        if self.coords:
            image = torch.cat([image, _coord_grid(image)], dim=1)
        feats = self.encoder(image)
        film: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
        if self.context is not None:
            g = self.context(feats[-1])
            if self.cfg_context == "add":
                feats[-1] = feats[-1] + g
            else:
                for name, part in zip(self.decoders, torch.split(g, [2 * d.out_channels for d in self.decoders.values()], 1)):
                    gain, offset = part.chunk(2, dim=1)
                    film[name] = (1.0 + gain, offset)

        def decode(name: str) -> torch.Tensor:
            y = self.decoders[name](feats)
            if name in film:
                y = y * film[name][0] + film[name][1]
            return y

        shared = decode("shared") if "shared" in self.decoders else None
        B = image.shape[0]
        if obj_index is None:
            obj_index = torch.zeros(B, dtype=torch.long, device=image.device)
        wanted = [h for h in self.heads if heads is None or h in heads]
        # Heads that read the same features are one 1 x 1 convolution: oneDNN's backward of a convolution
        # with a few output channels costs about as much as one with many (docs/train.md).
        groups = [wanted] if shared is not None else [[h] for h in wanted]
        out = {}
        for names in groups:
            feat = shared if shared is not None else decode(names[0])
            if self.coords:
                feat = torch.cat([feat, _coord_grid(feat)], dim=1)
            with torch.autocast(image.device.type, enabled=False):  # outputs in fp32 under bf16 autocast
                out.update(self._outputs(feat.float(), names, obj_index))
        for h in wanted:
            if h in COORD_HEADS:
                out[h] = out[h] * self.coord_scale_mm[obj_index].view(B, 1, 1, 1)
        return out

    def _outputs(self, feat: torch.Tensor, names: list[str], obj_index: torch.Tensor) -> dict[str, torch.Tensor]:
        """The linear 1 x 1 outputs of the heads ``names`` from one feature map (B, C_in, H, W), computed
        as one convolution and split: {head: (B, C_head, H, W)} in output units. With several output
        slices, each sample takes its own object's (no (B, n_objects x C) maps)."""
        sizes = [self.heads[h] for h in names]
        convs = [self.outputs[h] for h in names]
        if self.n_slices == 1:
            y = F.conv2d(feat, torch.cat([c.weight for c in convs]), torch.cat([c.bias for c in convs]))
        else:
            n = self.n_slices
            w = torch.cat([c.weight.view(n, s, -1) for c, s in zip(convs, sizes)], 1)[obj_index]  # (B, C, C_in)
            b = torch.cat([c.bias.view(n, s) for c, s in zip(convs, sizes)], 1)[obj_index]  # (B, C)
            y = torch.einsum("bkhw,bck->bchw", feat, w) + b[:, :, None, None]
        return dict(zip(names, torch.split(y, sizes, dim=1)))


def build_model(cfg: ModelConfig, method: str, n_objects: int = 1, coord_scale_mm: list[float] | None = None) -> CslNet:
    """The network for a method (csl or a baseline) and ``n_objects`` objects."""
    return CslNet(cfg, heads_for(method), n_objects, coord_scale_mm)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
