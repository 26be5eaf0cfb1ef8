"""The two 1-D networks of the toy study (same architecture within each group of Table I).

- :class:`EncoderHead`: angle and vector outputs. Strided conv encoder, then a fully connected head.
- :class:`EncoderDecoder`: object-point image outputs. The same encoder, a decoder that upsamples
  back to the input resolution, with shortcuts (concatenation) from every encoder level.

Input: ``(B, 1, W)`` float32 1-D images (W divisible by 2**levels).
"""

from __future__ import annotations

import torch
from torch import nn


ACTIVATIONS = {"selu": nn.SELU, "silu": nn.SiLU, "relu": nn.ReLU, "elu": nn.ELU}


def _conv(c_in: int, c_out: int, act: str, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv1d(c_in, c_out, 3, stride=stride, padding=1), ACTIVATIONS[act]())


class Encoder(nn.Module):
    """Levels of (conv, conv); every level after the first halves the length.

    widths: channels per level, e.g. (8, 16, 32, 32); act: activation name (see ``ACTIVATIONS``).
    Returns the feature of every level, ``[(B, widths[l], W / 2**l)]``.
    """

    def __init__(self, widths: tuple[int, ...], act: str = "selu"):
        super().__init__()
        levels, c = [], 1
        for i, w in enumerate(widths):
            levels.append(nn.Sequential(_conv(c, w, act, stride=1 if i == 0 else 2), _conv(w, w, act)))
            c = w
        self.levels = nn.ModuleList(levels)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        feats = []
        for level in self.levels:
            x = level(x)
            feats.append(x)
        return feats


class EncoderHead(nn.Module):
    """Encoder + fully connected head: ``(B, 1, W)`` -> ``(B, out_dim)`` (linear output)."""

    def __init__(self, out_dim: int, width: int, widths: tuple[int, ...] = (8, 16, 32, 32), hidden: int = 128,
                 act: str = "selu"):
        super().__init__()
        self.encoder = Encoder(widths, act)
        A = ACTIVATIONS[act]
        n_flat = widths[-1] * (width // 2 ** (len(widths) - 1))
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(n_flat, hidden), A(),
                                  nn.Linear(hidden, hidden), A(), nn.Linear(hidden, out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.encoder(x)[-1])


class EncoderDecoder(nn.Module):
    """Encoder/decoder with shortcuts: ``(B, 1, W)`` -> ``(B, W, out_ch)`` (linear output per pixel)."""

    def __init__(self, out_ch: int = 2, widths: tuple[int, ...] = (8, 16, 32, 32), act: str = "selu"):
        super().__init__()
        self.encoder = Encoder(widths, act)
        ups, fuses = [], []
        for l in range(len(widths) - 1, 0, -1):
            c_deep, c_skip = widths[l], widths[l - 1]
            ups.append(nn.ConvTranspose1d(c_deep, c_skip, 2, stride=2))
            fuses.append(nn.Sequential(_conv(2 * c_skip, c_skip, act), _conv(c_skip, c_skip, act)))
        self.ups, self.fuses = nn.ModuleList(ups), nn.ModuleList(fuses)
        self.out = nn.Conv1d(widths[0], out_ch, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        feats = self.encoder(x)
        y = feats[-1]
        for up, fuse, skip in zip(self.ups, self.fuses, reversed(feats[:-1])):
            y = fuse(torch.cat([up(y), skip], 1))
        return self.out(y).transpose(1, 2)
