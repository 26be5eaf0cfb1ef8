"""The detector network: dense per-cell detection at 1/4 of the input (after FCOS, Tian et al. 2019).

Input ``image (B, 1, Hi, Wi)`` (normalised grey, Hi and Wi multiples of 32). Outputs at 1/4 of the
input (``data.STRIDE``), one tensor per head:

* ``cls`` (B, C, Ho, Wo): per-category logits of "this cell shows an object of category c"
  (``probs``: their sigmoids, also the visible masks of the detections);
* ``box`` (B, 4, Ho, Wo): log of the distances (in units of STRIDE input pixels) from the cell centre to
  the left, top, right, bottom edge of that object's visible box;
* ``ctr`` (B, 1, Ho, Wo): centre-ness logit (how central the cell is in its object's box).

Encoder (``model.encoder: own``): five levels at 1/2 .. 1/32, each a strided 3 x 3 conv and
residual 3 x 3 blocks (BatchNorm, ReLU, He init); or (``trunk``, or a trunk folder) the pose
networks' encoder (:class:`cslpose_cli.nn.model.Encoder`, four levels to 1/16) with the weights of
the pretrained trunk (:mod:`cslpose_cli.nn.trunk`). Decoder: 1 x 1 lateral convs and nearest
upsampling from the coarsest level to 1/4 (a feature pyramid's top-down path), a 3 x 3 conv; heads:
3 x 3 conv, ReLU, 1 x 1 conv. The class bias starts at logit(0.01) (focal-loss practice: most cells
are background).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import torch
from torch import nn
from torch.nn import functional as F

from ..config import ModelConfig
from ..errors import ConfigError
from ..nn.model import Encoder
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


class _OwnEncoder(Encoder):
    """``model.encoder: own``: per level a strided 3 x 3 conv and residual blocks; features at 1/2 .. 1/32
    (the pose Encoder's ``levels`` / ``channels`` / ``forward``, other levels)."""

    def __init__(self, cfg: DetectModelConfig):
        nn.Module.__init__(self)
        self.levels = nn.ModuleList()
        c = 1
        for w, n in zip(cfg.widths, cfg.blocks):
            self.levels.append(nn.Sequential(_cbr(c, w, 3, 2), *[_Residual(w) for _ in range(n)]))
            c = w
        self.channels = list(cfg.widths)


class DenseDetector(nn.Module):
    """See the module docstring; ``categories``: the number of object categories C; ``trunk``: the
    pose model keys of a trunk encoder (:data:`cslpose_cli.nn.trunk.ARCH_KEYS`) for ``model.encoder``
    other than ``own`` (its weights are loaded apart: :func:`trunk_encoder`)."""

    def __init__(self, cfg: DetectModelConfig, categories: int, trunk: dict | None = None):
        super().__init__()
        if trunk is not None:
            self.encoder = Encoder(ModelConfig(**trunk))
        else:
            self.encoder = _OwnEncoder(cfg)
        if cfg.freeze_levels > len(self.encoder.levels):
            raise ConfigError(f"is {cfg.freeze_levels}, but the encoder has {len(self.encoder.levels)} levels",
                              entry="model.freeze_levels")
        d = cfg.decoder_width
        self.lateral = nn.ModuleList([nn.Conv2d(c, d, 1) for c in self.encoder.channels[1:]])  # 1/4 .. coarsest
        self.smooth = _cbr(d, d)
        self.cls = _head(d, cfg.head_width, categories)
        self.box = _head(d, cfg.head_width, 5)  # 4 log distances + the centre-ness logit
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        nn.init.constant_(self.cls[-1].bias, -math.log(99.0))  # sigmoid = 0.01
        nn.init.normal_(self.box[-1].weight, 0.0, 0.01)
        self.freeze_levels = cfg.freeze_levels  # a count, not a submodule: the weights stay in the state dict once
        for level in self._frozen():
            level.requires_grad_(False)

    def _frozen(self) -> list[nn.Module]:
        return list(self.encoder.levels[:self.freeze_levels])

    def train(self, mode: bool = True):
        """As nn.Module's, but the frozen encoder levels (``model.freeze_levels``) stay in eval mode."""
        super().train(mode)
        for level in self._frozen():
            level.eval()
        return self

    def load_state_dict(self, state, *args, **kwargs):
        """As nn.Module's; also takes the weights of runs from before ``model.encoder`` (keys ``levels.*``)."""
        state = {("encoder." + k if k.startswith("levels.") else k): v for k, v in state.items()}
        return super().load_state_dict(state, *args, **kwargs)

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        feats = self.encoder(image)
        y = self.lateral[-1](feats[-1])
        for lat, f in zip(reversed(self.lateral[:-1]), reversed(feats[1:-1])):
            y = F.interpolate(y, size=f.shape[-2:], mode="nearest") + lat(f)
        y = self.smooth(y)
        box = self.box(y)
        cls = self.cls(y)
        return {"cls": cls, "probs": torch.sigmoid(cls.float()), "box": box[:, :4], "ctr": box[:, 4:]}


def trunk_encoder(encoder: str) -> tuple[dict | None, dict[str, torch.Tensor]]:
    """``model.encoder`` -> (the trunk encoder's pose model keys, its weights), or (None, {}) for ``own``.
    ConfigError naming ``model.encoder`` for a value that is none of own, trunk or an existing path."""
    from ..nn.trunk import read_trunk, resolve_init

    if encoder == "own":
        return None, {}
    if encoder != "trunk" and not Path(encoder).exists():
        raise ConfigError(f"{encoder!r} is not own, trunk, or a trunk folder, run folder or checkpoint.pt",
                          entry="model.encoder")
    trunk = read_trunk(resolve_init(encoder))
    return dict(trunk.arch), {k[len("encoder."):]: v for k, v in trunk.state.items() if k.startswith("encoder.")}


@dataclass
class RawDetection:
    """A decoded detection in input pixels: category index, score, box [x, y, w, h]."""

    category: int
    score: float
    box: tuple[float, float, float, float]


def cell_scores(out: dict[str, torch.Tensor]) -> torch.Tensor:
    """(B, C, Ho, Wo) detection scores per cell: sqrt(class probability x centre-ness), as FCOS ranks."""
    return torch.sqrt(out["probs"] * torch.sigmoid(out["ctr"].float()))


def decode(out: dict[str, torch.Tensor], *, top_k: int = 100, threshold: float = 0.05, iou: float = 0.6,
           rows: int | None = None) -> list[list[RawDetection]]:
    """Network outputs -> detections per image, best first, boxes in input pixels.

    Candidates are the cells that are the maximum of their 3 x 3 neighbourhood in a category's score
    map (at most 4 x top_k, scores >= ``threshold``); each gives the box its distances describe;
    per category, boxes overlapping a better one by IoU > ``iou`` are dropped (OpenCV's NMS); the
    ``top_k`` best remain. One object may so be reported as several categories, each with its
    score: that measured better (COCO AP) than keeping only the best category. ``rows``: the cell rows
    that show the image (the rest is the input's zero padding and gives no detections).
    """
    import cv2

    score = cell_scores(out)
    if rows is not None:
        score[:, :, rows:] = 0.0
    peaks = score * (F.max_pool2d(score, 3, 1, 1) == score)
    b, c, ho, wo = score.shape
    vals, idx = peaks.reshape(b, -1).topk(min(4 * top_k, c * ho * wo))
    dist = torch.exp(out["box"].float().clamp(max=10.0)) * STRIDE
    result = []
    for i in range(b):
        keep = vals[i] >= threshold
        v, k = vals[i][keep].tolist(), idx[i][keep]
        cat, cell = k // (ho * wo), k % (ho * wo)
        iy, ix = cell // wo, cell % wo
        d = dist[i][:, iy, ix].T.tolist()
        cands: dict[int, list] = {}
        for s, ci, x, y, (l, t, r, bt) in zip(v, cat.tolist(), ix.tolist(), iy.tolist(), d):
            cx, cy = (x + 0.5) * STRIDE, (y + 0.5) * STRIDE
            cands.setdefault(ci, []).append((s, (cx - l, cy - t, l + r, t + bt)))
        dets = []
        for ci, group in cands.items():
            boxes = [list(bx) for _, bx in group]
            scores = [s for s, _ in group]
            for j in np.asarray(cv2.dnn.NMSBoxes(boxes, scores, threshold, iou)).reshape(-1):
                dets.append(RawDetection(ci, scores[j], tuple(boxes[j])))
        dets.sort(key=lambda r: -r.score)
        result.append(dets[:top_k])
    return result
