"""The detector network: a centre-point detector (after CenterNet, Zhou et al. 2019, "Objects as Points").

Input ``image (B, 1, Hi, Wi)`` (normalised grey, Hi and Wi multiples of 32). Outputs at 1/4 of the
input (``data.STRIDE``), one tensor per head:

* ``heat`` (B, C, Ho, Wo): per-category centre logits (sigmoid -> the score of an object centred in that cell);
* ``box`` (B, 4, Ho, Wo): log(w / STRIDE), log(h / STRIDE) of the visible box and the centre's sub-cell offset (x, y);
* ``mask`` (B, C, Ho, Wo): per-category visible-mask logits (with ``model.masks``).

Encoder: five levels at 1/2 .. 1/32, each a strided 3 x 3 conv and residual 3 x 3 blocks (BatchNorm,
ReLU, He init); decoder: 1 x 1 lateral convs and nearest upsampling from 1/32 to 1/4 (a feature
pyramid's top-down path), a 3 x 3 conv; heads: 3 x 3 conv, ReLU, 1 x 1 conv. The heatmap's bias
starts at logit(0.1) (focal-loss practice: few cells are centres).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from .config import DetectModelConfig
from .data import STRIDE


def _cbr(c_in: int, c_out: int, k: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, k, stride, k // 2, bias=False), nn.BatchNorm2d(c_out),
                         nn.ReLU(inplace=True))


class _Residual(nn.Module):
    def __init__(self, c: int):
        super().__init__()
        self.body = nn.Sequential(_cbr(c, c), nn.Conv2d(c, c, 3, 1, 1, bias=False), nn.BatchNorm2d(c))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.body(x))


def _head(c_in: int, width: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, width, 3, 1, 1), nn.ReLU(inplace=True), nn.Conv2d(width, c_out, 1))


class CenterDetector(nn.Module):
    """See the module docstring; ``categories``: the number of object categories C."""

    def __init__(self, cfg: DetectModelConfig, categories: int):
        super().__init__()
        self.levels = nn.ModuleList()
        c = 1
        for w, n in zip(cfg.widths, cfg.blocks):
            self.levels.append(nn.Sequential(_cbr(c, w, 3, 2), *[_Residual(w) for _ in range(n)]))
            c = w
        d = cfg.decoder_width
        self.lateral = nn.ModuleList([nn.Conv2d(w, d, 1) for w in cfg.widths[1:]])  # 1/4 .. 1/32
        self.smooth = _cbr(d, d)
        self.heat = _head(d, cfg.head_width, categories)
        self.box = _head(d, cfg.head_width, 4)
        self.mask = _head(d, cfg.head_width, categories) if cfg.masks else None
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        nn.init.constant_(self.heat[-1].bias, -math.log(9.0))  # sigmoid = 0.1
        for head in (self.box, self.mask):
            if head is not None:
                nn.init.normal_(head[-1].weight, 0.0, 0.01)

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        feats = []
        x = image
        for level in self.levels:
            x = level(x)
            feats.append(x)
        y = self.lateral[-1](feats[-1])
        for lat, f in zip(reversed(self.lateral[:-1]), reversed(feats[1:-1])):
            y = F.interpolate(y, size=f.shape[-2:], mode="nearest") + lat(f)
        y = self.smooth(y)
        out = {"heat": self.heat(y), "box": self.box(y)}
        if self.mask is not None:
            out["mask"] = self.mask(y)
        return out


@dataclass
class RawDetection:
    """A decoded detection in input pixels: category index, score, box [x, y, w, h], and the
    mask logits' category channel index (same as ``category``)."""

    category: int
    score: float
    box: tuple[float, float, float, float]


def decode(heat: torch.Tensor, box: torch.Tensor, *, top_k: int = 100, threshold: float = 0.05
           ) -> list[list[RawDetection]]:
    """Peaks of the heatmaps -> detections per image, best first.

    heat (B, C, Ho, Wo) logits, box (B, 4, Ho, Wo); a peak is a cell that is the maximum of its 3 x 3
    neighbourhood in its category (this replaces non-maximum suppression); the ``top_k`` best peaks
    over all categories with score >= ``threshold`` are kept. Boxes in input pixels.
    """
    prob = torch.sigmoid(heat.float())
    peaks = prob * (F.max_pool2d(prob, 3, 1, 1) == prob)
    b, c, ho, wo = prob.shape
    scores, idx = peaks.view(b, -1).topk(min(top_k, c * ho * wo))
    out = []
    for i in range(b):
        dets = []
        for s, k in zip(scores[i].tolist(), idx[i].tolist()):
            if s < threshold:
                break
            cat, cell = divmod(k, ho * wo)
            iy, ix = divmod(cell, wo)
            lw, lh, ox, oy = box[i, :, iy, ix].float().tolist()
            w, h = math.exp(min(lw, 10.0)) * STRIDE, math.exp(min(lh, 10.0)) * STRIDE
            cx, cy = (ix + ox) * STRIDE, (iy + oy) * STRIDE
            dets.append(RawDetection(cat, s, (cx - w / 2, cy - h / 2, w, h)))
        out.append(dets)
    return out
