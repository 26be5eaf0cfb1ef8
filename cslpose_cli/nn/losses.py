"""Losses of csl and of the object-coordinate baselines (torch, batched, no loops over pixels).

Shapes: ``B`` images, output grid ``n x n``; maps ``(B, 3, n, n)`` mm in the model frame unless
said otherwise; ``mask (B, n, n)`` float 0/1 (valid visible pixels of the instance).

* Phase 1: segmentation BCE + masked coordinate losses (csl: star and dash; baselines: object
  points with their symmetry handling, see :func:`coord_loss_baseline`). Coordinate errors are per
  pixel ``|e|^2`` (l2) or ``sum |e_i|`` (l1) in units of the object's ``coord_scale`` (so all
  objects weigh alike), averaged over the valid pixels of the batch.
* Phase 2 adds Gaussian negative log-likelihoods, capped per pixel: of the reprojection residual
  ``d`` (px, original image) of the recovered object point, ``1/2 d^T Omega d - 1/2 log det Omega``
  with ``Omega = W^T W + eps I``, and of the depth residual ``r`` (mm),
  ``1/2 omega r^2 - 1/2 log omega`` with ``omega = s^2 + eps``. The recovered point is the
  destarred star output for csl (the symmetric equivalent chosen with the GT pose as oracle,
  differentiable w.r.t. the star output) and the aligned object-point output for the baselines.

Symmetry conventions are those of ``geometry/csl.py``: star angles in ``spec.frame`` about
``spec.center``. Continuous symmetries are sampled at ``continuous_samples`` angles for the min of
pmos / imos (10 degree steps for the default 36).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..config import LossConfig
from ..geometry.symmetry import SymmetrySpec

BIG = 1e12


@dataclass
class SymmetryTable:
    """Per-object symmetry tensors of one network (index = the network's object index).

    order (K,) int64; center (K, 3); frame (K, 3, 3) columns (u, v, a); R (K, M, 3, 3), t (K, M, 3)
    mm: the group's transforms p -> R p + t (identity first), padded to M with identities;
    valid (K, M) bool.
    """

    order: torch.Tensor
    center: torch.Tensor
    frame: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    valid: torch.Tensor

    @classmethod
    def build(cls, specs: list[SymmetrySpec], continuous_samples: int) -> "SymmetryTable":
        Rs, ts = [], []
        for s in specs:
            R, t = s.sample_continuous(continuous_samples) if s.order == 0 else s.transforms()
            Rs.append(R)
            ts.append(t)
        M = max(len(R) for R in Rs)
        Rp = np.tile(np.eye(3), (len(specs), M, 1, 1))
        tp = np.zeros((len(specs), M, 3))
        valid = np.zeros((len(specs), M), dtype=bool)
        for k, (R, t) in enumerate(zip(Rs, ts)):
            Rp[k, :len(R)], tp[k, :len(R)], valid[k, :len(R)] = R, t, True
        f32 = torch.float32
        return cls(order=torch.tensor([s.order for s in specs], dtype=torch.long),
                   center=torch.tensor(np.stack([s.center for s in specs]), dtype=f32),
                   frame=torch.tensor(np.stack([s.frame for s in specs]), dtype=f32),
                   R=torch.tensor(Rp, dtype=f32), t=torch.tensor(tp, dtype=f32), valid=torch.tensor(valid))

    def to(self, device) -> "SymmetryTable":
        return SymmetryTable(*(getattr(self, k).to(device) for k in ("order", "center", "frame", "R", "t", "valid")))


def _masked_mean(per_pixel: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (per_pixel * mask).sum() / mask.sum().clamp_min(1.0)


def pixel_error(pred: torch.Tensor, target: torch.Tensor, kind: str, scale: torch.Tensor) -> torch.Tensor:
    """Per-pixel coordinate error (B, n, n) of (B, 3, n, n) maps in units of scale (B,) mm."""
    e = (pred - target) / scale.view(-1, 1, 1, 1)
    return (e * e).sum(1) if kind == "l2" else e.abs().sum(1)


def _to_axis(p: torch.Tensor, center: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
    """(B, 3, n, n) model points -> axis-frame coordinates q = F^T (p - c), (B, 3, n, n)."""
    return torch.einsum("bji,bjhw->bihw", frame, p - center.view(-1, 3, 1, 1))


def _from_axis(q: torch.Tensor, center: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
    return torch.einsum("bij,bjhw->bihw", frame, q) + center.view(-1, 3, 1, 1)


def destar_oracle(star: torch.Tensor, xyz_gt: torch.Tensor, order: torch.Tensor, center: torch.Tensor,
                  frame: torch.Tensor) -> torch.Tensor:
    """Training-time reverse operation: each star point's symmetric equivalent nearest (in angle about
    the axis) to the GT object point.

    star, xyz_gt (B, 3, n, n) mm model frame; order (B,) (0 continuous, 1 none, n); center (B, 3);
    frame (B, 3, 3) -> (B, 3, n, n) mm model frame, differentiable w.r.t. ``star`` (the choice of
    the equivalent is not). Discrete: angle psi / n + 2 pi k / n with the k nearest to the GT angle;
    continuous: the GT angle with the predicted radius and height; none: the star itself.
    """
    q = _to_axis(star, center, frame)
    qg = _to_axis(xyz_gt, center, frame)
    qx, qy, qz = q[:, 0], q[:, 1], q[:, 2]
    r2 = qx * qx + qy * qy
    small = r2 < 1e-12
    rho = torch.sqrt(r2 + 1e-12)
    psi = torch.atan2(torch.where(small, torch.zeros_like(qy), qy), torch.where(small, torch.ones_like(qx), qx))
    phi_gt = torch.atan2(qg[:, 1], qg[:, 0])
    n = order.view(-1, 1, 1).to(star.dtype)
    n_safe = n.clamp_min(1.0)
    step = 2.0 * math.pi / n_safe
    k = torch.round((phi_gt - psi / n_safe) / step).detach()
    phi_disc = psi / n_safe + k * step
    phi = torch.where(n == 0, phi_gt, phi_disc)
    q_rec = torch.stack([rho * torch.cos(phi), rho * torch.sin(phi), qz], dim=1)
    rec = _from_axis(q_rec, center, frame)
    return torch.where((n == 1).unsqueeze(1), star, rec)


def project(p_obj: torch.Tensor, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor):
    """Model points (B, 3, n, n) -> (uv (B, 2, n, n) px, z (B, n, n) mm) under the pose (R, t) and K
    (B, 3, 3). Depths are clamped to >= 1 mm before dividing."""
    X = torch.einsum("bij,bjhw->bihw", R, p_obj) + t.view(-1, 3, 1, 1)
    z = X[:, 2]
    x = torch.einsum("bij,bjhw->bihw", K, X)
    uv = x[:, :2] / x[:, 2:3].clamp_min(1.0)
    return uv, z


def reprojection_nll(p_obj: torch.Tensor, W: torch.Tensor, batch: dict, cfg: LossConfig) -> torch.Tensor:
    """Per-pixel capped NLL (B, n, n) of the reprojection residual; W (B, 4, n, n) row-major 2 x 2."""
    uv, _ = project(p_obj, batch["R_m2c"], batch["t_m2c"], batch["K"])
    d = uv - batch["uv"]
    w0, w1, w2, w3 = W[:, 0], W[:, 1], W[:, 2], W[:, 3]
    Wd0 = w0 * d[:, 0] + w1 * d[:, 1]
    Wd1 = w2 * d[:, 0] + w3 * d[:, 1]
    quad = Wd0 * Wd0 + Wd1 * Wd1 + cfg.info_eps * (d * d).sum(1)
    o00 = w0 * w0 + w2 * w2 + cfg.info_eps
    o11 = w1 * w1 + w3 * w3 + cfg.info_eps
    o01 = w0 * w1 + w2 * w3
    logdet = torch.log((o00 * o11 - o01 * o01).clamp_min(1e-30))
    return torch.clamp(0.5 * quad - 0.5 * logdet, max=cfg.nll_cap)


def depth_nll(p_obj: torch.Tensor, s: torch.Tensor, batch: dict, cfg: LossConfig) -> torch.Tensor:
    """Per-pixel capped NLL (B, n, n) of the depth residual; s (B, 1, n, n) with omega = s^2 + eps."""
    R, t = batch["R_m2c"], batch["t_m2c"]
    z_pred = (torch.einsum("bj,bjhw->bhw", R[:, 2], p_obj) + t[:, 2].view(-1, 1, 1))
    z_gt = (torch.einsum("bj,bjhw->bhw", R[:, 2], batch["xyz"]) + t[:, 2].view(-1, 1, 1))
    r = z_pred - z_gt
    omega = s[:, 0] * s[:, 0] + cfg.info_eps
    return torch.clamp(0.5 * omega * r * r - 0.5 * torch.log(omega), max=cfg.nll_cap)


def coord_loss_baseline(pred: torch.Tensor, xyz: torch.Tensor, mask: torch.Tensor, method: str,
                        R_s: torch.Tensor, t_s: torch.Tensor, valid_s: torch.Tensor, kind: str,
                        scale: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Object-point loss of a baseline and the transform index chosen per pixel.

    pred, xyz (B, 3, n, n); R_s (B, M, 3, 3), t_s (B, M, 3), valid_s (B, M): each image's symmetry
    transforms. plain: identity; pmos: min over transforms per pixel; imos: min over transforms of
    the image's summed error. Returns (loss, m (B, n, n) int64).
    """
    B = pred.shape[0]
    if method == "plain":
        err = pixel_error(pred, xyz, kind, scale)
        return _masked_mean(err, mask), torch.zeros(err.shape, dtype=torch.long, device=pred.device)
    targets = torch.einsum("bmij,bjhw->bmihw", R_s, xyz) + t_s[..., None, None]  # (B, M, 3, n, n)
    e = (pred.unsqueeze(1) - targets) / scale.view(-1, 1, 1, 1, 1)
    err = (e * e).sum(2) if kind == "l2" else e.abs().sum(2)  # (B, M, n, n)
    err = torch.where(valid_s[..., None, None], err, torch.full_like(err, BIG))
    if method == "pmos":
        best, m = err.min(dim=1)
        return _masked_mean(best, mask), m
    per_image = (err * mask.unsqueeze(1)).sum((2, 3)) + torch.where(valid_s, 0.0, BIG)  # (B, M)
    best, m_img = per_image.min(dim=1)
    loss = best.sum() / mask.sum().clamp_min(1.0)
    return loss, m_img.view(B, 1, 1).expand_as(mask).contiguous()


def align_baseline(pred: torch.Tensor, m: torch.Tensor, R_s: torch.Tensor, t_s: torch.Tensor) -> torch.Tensor:
    """Undo the chosen symmetry transform: p = R_m^T (pred - t_m); m (B, n, n) -> (B, 3, n, n)."""
    B = pred.shape[0]
    bidx = torch.arange(B, device=pred.device).view(B, 1, 1).expand_as(m)
    R = R_s[bidx, m]  # (B, n, n, 3, 3)
    t = t_s[bidx, m]  # (B, n, n, 3)
    diff = pred.permute(0, 2, 3, 1) - t
    return torch.einsum("bhwji,bhwj->bihw", R, diff)


def compute_losses(out: dict, batch: dict, method: str, phase: int, table: SymmetryTable, cfg: LossConfig,
                   scale: torch.Tensor) -> dict[str, torch.Tensor]:
    """All losses of one batch. out: the network's heads; batch: the loader's dict (on the device);
    phase 1 or 2; scale (B,) mm per coordinate unit. Returns {"loss": total (differentiable), and
    detached parts: seg, star, dash | xyz, nll, depth_nll, point_err_mm}."""
    mask = batch["mask"]
    k = batch["obj_index"]
    parts: dict[str, torch.Tensor] = {}
    parts["seg"] = F.binary_cross_entropy_with_logits(out["seg"][:, 0], mask)
    total = cfg.seg_weight * parts["seg"]
    if method == "csl":
        parts["star"] = _masked_mean(pixel_error(out["star"], batch["star"], cfg.coord, scale), mask)
        parts["dash"] = _masked_mean(pixel_error(out["dash"], batch["dash"], cfg.coord, scale), mask)
        total = total + cfg.coord_weight * (parts["star"] + parts["dash"])
        p_rec = destar_oracle(out["star"], batch["xyz"], table.order[k], table.center[k], table.frame[k])
    else:
        R_s, t_s, valid_s = table.R[k], table.t[k], table.valid[k]
        parts["xyz"], m = coord_loss_baseline(out["xyz"], batch["xyz"], mask, method, R_s, t_s, valid_s, cfg.coord, scale)
        total = total + cfg.coord_weight * parts["xyz"]
        p_rec = align_baseline(out["xyz"], m, R_s, t_s)
    if phase >= 2:
        parts["nll"] = _masked_mean(reprojection_nll(p_rec, out["w"], batch, cfg), mask)
        total = total + cfg.nll_weight * parts["nll"]
        if cfg.depth_weight > 0:
            parts["depth_nll"] = _masked_mean(depth_nll(p_rec, out["depth_w"], batch, cfg), mask)
            total = total + cfg.depth_weight * parts["depth_nll"]
    with torch.no_grad():
        parts["point_err_mm"] = _masked_mean((p_rec - batch["xyz"]).norm(dim=1), mask)
    result = {key: v.detach() for key, v in parts.items()}
    result["loss"] = total
    return result
