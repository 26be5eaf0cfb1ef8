"""The pieces of training: network shapes and init, losses against naive references, crops and sampling."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from cslpose_cli.config import AugmentConfig, CropConfig, DataConfig, LossConfig, ModelConfig
from cslpose_cli.geometry import csl
from cslpose_cli.geometry.rotations import axis_angle_to_matrix
from cslpose_cli.geometry.symmetry import SymmetrySpec
from cslpose_cli.nn import data as D
from cslpose_cli.nn import losses as L
from cslpose_cli.nn.model import build_model, count_parameters
from cslpose_cli.training.loader import StepBatchSampler

torch.set_num_threads(1)  # 2 OpenMP threads on the shared 2-core machine were many times slower
TINY = ModelConfig(widths=[8, 8, 16, 16], dense_layers=[1, 1, 1, 1], growth=[4, 4, 4, 4], decoder_widths=[16, 8, 8],
                   decoder_layers=[1, 1, 1], decoder_growth=[4, 4, 4])


@pytest.mark.parametrize("decoders,context,coords", [("separate", "none", False), ("shared", "none", False),
                                                     ("shared", "film", True), ("separate", "film", False),
                                                     ("shared", "add", True)])
@pytest.mark.parametrize("method,n_obj", [("csl", 1), ("pmos", 1), ("csl", 3)])
def test_model_heads_at_half_resolution(decoders, context, coords, method, n_obj):
    cfg = ModelConfig(**{**TINY.__dict__, "decoders": decoders, "context": context, "coords": coords})
    model = build_model(cfg, method, n_obj, [50.0 + 10 * k for k in range(n_obj)])
    out = model(torch.randn(2, 1, 32, 32), torch.tensor([0, n_obj - 1]))
    want = {"seg": 1, "w": 4, "depth_w": 1, **({"star": 3, "dash": 3} if method == "csl" else {"xyz": 3})}
    assert {k: v.shape for k, v in out.items()} == {k: (2, c, 16, 16) for k, c in want.items()}
    # Selecting a head subset computes only those.
    assert set(model(torch.randn(1, 1, 32, 32), heads=["seg"])) == {"seg"}


def test_shared_objects_pick_their_own_output_slice():
    model = build_model(TINY, "csl", 2, [10.0, 1000.0])
    x = torch.randn(1, 1, 32, 32)
    a = model(x, torch.tensor([0]))["star"]
    b = model(x, torch.tensor([1]))["star"]
    assert not torch.allclose(a * 100, b)  # different output convs, not only the scale
    both = model(torch.cat([x, x]), torch.tensor([0, 1]))["star"]
    assert torch.allclose(both[0], a[0], rtol=1e-4, atol=1e-3) and torch.allclose(both[1], b[0], rtol=1e-4, atol=1e-2)


def test_per_object_outputs_equal_the_full_output_conv_sliced():
    """A shared network computes only each sample's own object's output channels; they are the
    full 1 x 1 conv's channels of that object (as if every object's maps had been computed)."""
    model = build_model(dataclasses.replace(TINY, decoders="shared", context="add"), "csl", 7, [50.0] * 7).eval()
    seen = {}
    model.decoders["shared"].register_forward_hook(lambda m, i, o: seen.__setitem__("feat", o))
    x, idx = torch.randn(3, 1, 32, 32), torch.tensor([6, 0, 3])
    with torch.no_grad():
        out = model(x, idx)
        for h, c in model.heads.items():
            full = model.outputs[h](seen["feat"]).view(3, 7, c, 16, 16)[torch.arange(3), idx]
            if h in ("star", "dash"):
                full = full * 50.0
            assert torch.allclose(out[h], full, atol=1e-5), h


@pytest.mark.parametrize("n_obj", [1, 7])
def test_heads_computed_as_one_conv_equal_one_conv_per_head(n_obj):
    """The heads that read the shared decoder are one 1 x 1 convolution: their outputs and the
    output layers' gradients are those of each head's own convolution; heads not asked for get none."""
    model = build_model(dataclasses.replace(TINY, decoders="shared", context="add"), "csl", n_obj, [50.0] * n_obj)
    seen = {}
    model.decoders["shared"].register_forward_hook(lambda m, i, o: seen.__setitem__("feat", o))
    x, idx = torch.randn(3, 1, 32, 32), torch.tensor([n_obj - 1, 0, n_obj // 2])
    out = model(x, idx, ["seg", "star", "dash"])
    assert set(out) == {"seg", "star", "dash"}
    sum((v ** 2).mean() for v in out.values()).backward()
    fused_grads = {h: model.outputs[h].weight.grad.clone() for h in out}
    assert model.outputs["w"].weight.grad is None and model.outputs["depth_w"].weight.grad is None
    feat, ref_loss = seen["feat"].detach(), 0.0
    for h in out:
        conv, c = model.outputs[h], model.heads[h]
        ref = torch.nn.functional.conv2d(feat, conv.weight, conv.bias).view(3, n_obj, c, 16, 16)[torch.arange(3), idx]
        ref = ref * 50.0 if h in ("star", "dash") else ref
        assert torch.allclose(out[h], ref, atol=1e-5), h
        ref_loss = ref_loss + (ref ** 2).mean()
    model.zero_grad()
    ref_loss.backward()
    for h, g in fused_grads.items():
        assert torch.allclose(g, model.outputs[h].weight.grad, rtol=1e-4, atol=1e-7), h


def test_shared_outputs_serve_every_object_with_its_own_scale():
    cfg = dataclasses.replace(TINY, decoders="shared", shared_outputs=True)
    model = build_model(cfg, "csl", 500, [10.0 + k for k in range(500)]).eval()
    assert model.outputs["star"].out_channels == 3 and model.outputs["seg"].out_channels == 1
    x = torch.randn(1, 1, 32, 32).expand(2, 1, 32, 32)
    with torch.no_grad():
        out = model(x, torch.tensor([0, 490]))
    assert torch.allclose(out["seg"][0], out["seg"][1])  # one layer for all
    assert torch.allclose(out["star"][1] / 500.0, out["star"][0] / 10.0, rtol=1e-4, atol=1e-6)  # scaled per object


def test_lecun_init_keeps_selu_activations_normalised():
    torch.manual_seed(0)
    model = build_model(ModelConfig(), "csl")
    conv = model.encoder.levels[1][0][0]
    fan_in = conv.in_channels * 9
    assert abs(conv.weight.std().item() * math.sqrt(fan_in) - 1.0) < 0.05
    feats = model.encoder(torch.randn(4, 1, 64, 64))
    for f in feats:  # self-normalising: activations stay O(1) through the encoder
        assert 0.3 < f.std().item() < 3.0 and abs(f.mean().item()) < 1.0
    assert 5e6 < count_parameters(model) < 2e7


@pytest.mark.parametrize("norm,activation", [("none", "relu"), ("batch", "relu"), ("group", "selu")])
def test_norm_and_activation_options_build_and_start_near_constant(norm, activation):
    torch.manual_seed(0)
    cfg = ModelConfig(**{**TINY.__dict__, "norm": norm, "activation": activation, "output_init": 0.01})
    model = build_model(cfg, "csl", 2, [50.0, 50.0])
    kinds = {type(m).__name__ for m in model.modules()}
    assert ({"none": set(), "batch": {"BatchNorm2d"}, "group": {"GroupNorm"}}[norm] <= kinds)
    assert ("ReLU" if activation == "relu" else "SELU") in kinds
    out = model(torch.randn(2, 1, 32, 32), torch.tensor([0, 1]))
    # Output layers at 0.01 x their init scale: star within a few mm of its bias (0) at step 0, where
    # the full-scale init gives per-pixel noise of tens of mm.
    full = build_model(ModelConfig(**{**TINY.__dict__, "norm": norm, "activation": activation}), "csl", 2, [50.0, 50.0])
    small, big = out["star"].std().item(), full(torch.randn(2, 1, 32, 32), torch.tensor([0, 1]))["star"].std().item()
    assert small < 0.05 * big
    # He init for ReLU (std sqrt(2 / fan_in)), LeCun for SELU.
    conv = next(m for m in model.encoder.modules() if isinstance(m, torch.nn.Conv2d) and m.kernel_size == (3, 3))
    fan_in = conv.in_channels * 9
    gain = math.sqrt(2.0) if activation == "relu" else 1.0
    assert abs(conv.weight.std().item() * math.sqrt(fan_in) / gain - 1.0) < 0.15


@pytest.mark.parametrize("context", ["add", "film"])
def test_global_context_starts_as_none_and_then_acts(context):
    torch.manual_seed(0)
    plain = build_model(ModelConfig(**{**TINY.__dict__, "norm": "batch", "activation": "relu"}), "csl", 1, [50.0])
    torch.manual_seed(0)
    model = build_model(ModelConfig(**{**TINY.__dict__, "norm": "batch", "activation": "relu", "context": context}),
                        "csl", 1, [50.0])
    model.load_state_dict({**model.state_dict(), **plain.state_dict()})  # same weights but the context branch
    x = torch.randn(2, 1, 32, 32)
    assert torch.allclose(model(x)["star"], plain(x)["star"], atol=1e-6)  # zero-initialised: no effect at step 0
    with torch.no_grad():
        model.context[-1].weight.normal_()
    assert not torch.allclose(model(x)["star"], plain(x)["star"], atol=1e-3)


def test_bf16_autocast_keeps_the_outputs_in_fp32():
    model = build_model(TINY, "csl", 1, [50.0])
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(torch.randn(2, 1, 32, 32))
    assert all(v.dtype == torch.float32 for v in out.values())


# ------------------------------------------------------------------------------------------------
# Losses


SPECS = [SymmetrySpec(2, np.array([0.0, 0.0, 1.0]), np.zeros(3)),
         SymmetrySpec(0, np.array([0.0, 1.0, 0.0]), np.array([5.0, 0.0, -3.0])),
         SymmetrySpec(1),
         SymmetrySpec(4, np.array([0.0, 0.0, 1.0]), np.array([-7.0, 0.0, 0.0])),
         SymmetrySpec(3, np.array([1.0, 1.0, 0.0]) / math.sqrt(2), np.zeros(3))]


def _table_args(specs):
    table = L.SymmetryTable.build(specs, 36)
    k = torch.arange(len(specs))
    return table, k


def test_destar_oracle_inverts_star_for_every_symmetry_class():
    rng = np.random.default_rng(1)
    xyz = rng.normal(0, 40, size=(len(SPECS), 6, 5, 3))
    star = np.stack([csl.star(x, s) for x, s in zip(xyz, SPECS)])
    table, k = _table_args(SPECS)
    t = lambda a: torch.tensor(a, dtype=torch.float32).permute(0, 3, 1, 2)
    rec = L.destar_oracle(t(star), t(xyz), table.order[k], table.center[k], table.frame[k])
    # Exact for discrete and none; continuous: the GT angle with star's radius/height = the GT point.
    assert torch.allclose(rec, t(xyz), atol=1e-3)
    # Differentiable w.r.t. the star output (finite, non-zero gradients).
    s = t(star + rng.normal(0, 1, star.shape)).requires_grad_(True)
    L.destar_oracle(s, t(xyz), table.order[k], table.center[k], table.frame[k]).square().sum().backward()
    assert torch.isfinite(s.grad).all() and (s.grad.abs().sum((1, 2, 3)) > 0).all()


def test_destar_oracle_picks_the_candidate_of_geometry_csl():
    spec = SPECS[3]
    rng = np.random.default_rng(2)
    xyz = rng.normal(0, 30, size=(1, 4, 4, 3))
    noisy_star = csl.star(xyz, spec) + rng.normal(0, 0.5, xyz.shape)
    cands = csl.star_candidates(noisy_star, spec)  # (1, 4, 4, n, 3)
    best = np.take_along_axis(cands, np.argmin(np.linalg.norm(cands - xyz[..., None, :], axis=-1), -1)[..., None, None],
                              -2)[..., 0, :]
    table, _ = _table_args([spec])
    t = lambda a: torch.tensor(a, dtype=torch.float32).permute(0, 3, 1, 2)
    rec = L.destar_oracle(t(noisy_star), t(xyz), table.order, table.center, table.frame)
    assert torch.allclose(rec, t(best), atol=1e-3)


def test_reprojection_nll_matches_a_gaussian_log_density():
    from scipy.stats import multivariate_normal

    cfg = LossConfig(nll_cap=1e9, info_eps=1e-9)
    rng = np.random.default_rng(3)
    R = axis_angle_to_matrix(rng.normal(size=3), 0.7)
    t = np.array([5.0, -3.0, 400.0])
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    p = rng.normal(0, 30, size=(3, 2, 2))
    X = np.einsum("ij,jhw->ihw", R, p) + t[:, None, None]
    uv_true = (X[:2] / X[2:3]) * 500.0 + np.array([320.0, 240.0])[:, None, None]
    uv_obs = uv_true + rng.normal(0, 2, size=uv_true.shape)
    W = rng.normal(0, 1, size=(4, 2, 2))
    f = lambda a: torch.tensor(a[None], dtype=torch.float32)
    batch = {"R_m2c": f(R), "t_m2c": f(t), "K": f(K), "uv": f(uv_obs)}
    got = L.reprojection_nll(f(p), f(W), batch, cfg)[0].numpy()
    for i in range(2):
        for j in range(2):
            Wm = W[:, i, j].reshape(2, 2)
            cov = np.linalg.inv(Wm.T @ Wm)
            ref = -multivariate_normal(uv_true[:, i, j], cov).logpdf(uv_obs[:, i, j]) - math.log(2 * math.pi)
            assert got[i, j] == pytest.approx(ref, rel=1e-3, abs=1e-3)
    capped = L.reprojection_nll(f(p), f(W * 100), batch, LossConfig(nll_cap=5.0))
    assert capped.max() <= 5.0 + 1e-6


def test_baseline_losses_handle_symmetry_as_named():
    spec = SPECS[0]  # 2-fold about z
    rng = np.random.default_rng(4)
    xyz = torch.tensor(rng.normal(0, 30, size=(1, 3, 4, 4)), dtype=torch.float32)
    table, _ = _table_args([spec])
    R_s, t_s, valid = table.R[[0]], table.t[[0]], table.valid[[0]]
    flipped = torch.einsum("ij,bjhw->bihw", R_s[0, 1], xyz) + t_s[0, 1].view(1, 3, 1, 1)
    mixed = torch.where(torch.arange(4).view(1, 1, 1, 4) < 2, xyz, flipped)  # half the pixels flipped
    mask = torch.ones(1, 4, 4)
    scale = torch.tensor([30.0])
    loss = {m: {name: L.coord_loss_baseline(pred, xyz, mask, m, R_s, t_s, valid, "l2", scale)[0].item()
                for name, pred in (("same", xyz), ("flipped", flipped), ("mixed", mixed))}
            for m in ("plain", "pmos", "imos")}
    assert loss["plain"]["same"] == 0 and loss["plain"]["flipped"] > 1 and loss["plain"]["mixed"] > 0.5
    assert loss["pmos"]["flipped"] < 1e-9 and loss["pmos"]["mixed"] < 1e-9
    assert loss["imos"]["flipped"] < 1e-9 and loss["imos"]["mixed"] > 0.5  # one transform per image
    # The aligned prediction of pmos/imos is the GT object point again.
    _, m = L.coord_loss_baseline(flipped, xyz, mask, "imos", R_s, t_s, valid, "l2", scale)
    assert torch.allclose(L.align_baseline(flipped, m, R_s, t_s), xyz, atol=1e-4)


def test_continuous_symmetry_is_sampled_for_the_min():
    table = L.SymmetryTable.build([SPECS[1], SPECS[2]], 36)
    assert table.R.shape == (2, 36, 3, 3) and table.valid[0].all() and table.valid[1].sum() == 1
    # Every sampled transform keeps the axis point fixed.
    c = table.center[0]
    assert torch.allclose(torch.einsum("mij,j->mi", table.R[0], c) + table.t[0], c.expand(36, 3), atol=1e-4)


# ------------------------------------------------------------------------------------------------
# Crops and sampling


def test_crop_grid_matches_the_image_crop():
    H, W = 60, 80
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float32)
    center, side, n = np.array([37.3, 29.6]), 22.0, 11
    got = D.crop_image(np.stack([uu, vv], -1), center, side, n)
    assert np.allclose(got, D.crop_uv(center, side, n), atol=1 / 32 + 1e-4)  # OpenCV: 1/32 px sub-pixel steps
    c, s = D.box_center_side((10, 20, 31, 11))
    assert np.allclose(c, [25.0, 25.0]) and s == 31.0


def test_nearest_resampling_never_blends_across_the_mask():
    rng = np.random.default_rng(5)
    mask = rng.random((30, 40)) > 0.4
    values = rng.normal(size=(30, 40, 3)).astype(np.float32)
    bbox = np.array([100, 50, 40, 30])
    ii, jj, valid = D.nearest_in_window(bbox, mask, np.array([118.0, 66.0]), 37.0, 16)
    sampled = values[ii, jj][valid]
    pool = values[mask]
    assert valid.any() and all((np.abs(pool - v).sum(1) == 0).any() for v in sampled)


def test_batched_augmentation_equals_one_crop_at_a_time():
    rng = np.random.default_rng(7)
    imgs = rng.uniform(0, 255, (5, 16, 16, 3)).astype(np.float32)
    cfg = AugmentConfig()
    batch = D.augment_batch(imgs, [np.random.default_rng([1, k]) for k in range(5)], cfg)
    one = np.stack([D.augment(imgs[k], np.random.default_rng([1, k]), cfg) for k in range(5)])
    assert batch.shape == (5, 16, 16) and np.allclose(batch, one, atol=1e-4)
    # Contrast folded into the gray weights equals contrast on the colours, then gray.
    c = np.array([0.8, 1.1, 1.2], dtype=np.float32)
    off = AugmentConfig(contrast=[1.0, 1.0], noise_std=0.0, brightness=0.0)
    x = imgs[0]
    ref = D.to_gray((x - x.mean((0, 1))) * c + x.mean((0, 1)))

    class Fixed:  # a generator that draws the per-channel factors c
        def random(self):
            return 0.0

        def uniform(self, lo, hi, size=None):
            return c if size == 3 else np.float32(0.0)

    got = D.augment(x, Fixed(), AugmentConfig(per_channel_prob=1.0, noise_std=0.0, brightness=0.0))
    assert np.allclose(got, np.clip(ref, 0, 255), atol=1e-3)
    assert np.allclose(D.augment(x, np.random.default_rng(0), off), D.to_gray(x), atol=1e-3)


def test_augmentation_ranges_and_determinism():
    rng = np.random.default_rng(6)
    img = rng.uniform(0, 255, (16, 16, 3)).astype(np.float32)
    a = D.augment(img, np.random.default_rng([0, 1]), AugmentConfig())
    b = D.augment(img, np.random.default_rng([0, 1]), AugmentConfig())
    c = D.augment(img, np.random.default_rng([0, 2]), AugmentConfig())
    assert np.array_equal(a, b) and not np.array_equal(a, c) and a.min() >= 0 and a.max() <= 255
    off = AugmentConfig(contrast=[1.0, 1.0], noise_std=0.0, brightness=0.0)
    assert np.allclose(D.augment(img, rng, off), D.to_gray(img), atol=1e-3)


def test_sample_stream_is_independent_of_sharding_and_fresh_each_epoch(tmp_path):
    from _train_tiny import make_tiny_dataset

    root = make_tiny_dataset(tmp_path / "ds", n_images=4)
    data = DataConfig(dataset=str(root), workers=0)
    insts = D.index_instances(data, "csl")
    specs = D.object_symmetries(data, insts)
    ds = D.CropDataset(insts, sorted(specs), specs, "csl", data, CropConfig(input_size=32), AugmentConfig(), seed=3)
    L_ = len(ds)
    # One epoch visits every instance once; the next epoch draws new crops of the same instances.
    key = lambda i: (i.im_id, i.gt_id)
    assert sorted(map(key, (ds.instance_at(p) for p in range(L_)))) == sorted(map(key, insts))
    first = ds[0]
    again = D.CropDataset(insts, sorted(specs), specs, "csl", data, CropConfig(input_size=32), AugmentConfig(), seed=3)[0]
    assert all(torch.equal(first[k], again[k]) for k in first)
    later = next(p for p in range(L_, 2 * L_) if ds.instance_at(p) == ds.instance_at(0))
    assert not torch.equal(ds[later]["image"], first["image"])
    # Rank r of W gets disjoint slices of the same global batches.
    s0 = list(StepBatchSampler(2, 1, 3, rank=0, world=2))
    s1 = list(StepBatchSampler(2, 1, 3, rank=1, world=2))
    single = list(StepBatchSampler(4, 1, 3))
    assert [a + b for a, b in zip(s0, s1)] == single


def test_csl_targets_agree_with_the_object_coordinates(tmp_path):
    """The GT points recovered from dash + GT rotation equal the obj_coords maps at the same pixels."""
    from _train_tiny import make_tiny_dataset

    root = make_tiny_dataset(tmp_path / "ds", n_images=3)
    data = DataConfig(dataset=str(root), workers=0)
    crop = CropConfig(input_size=48)
    out = {}
    for method in ("csl", "plain"):
        insts = D.index_instances(data, method)
        specs = D.object_symmetries(data, insts)
        ds = D.CropDataset(insts, sorted(specs), specs, method, data, crop, AugmentConfig(), seed=0)
        out[method] = [ds[p] for p in range(len(ds))]
    for a, b in zip(out["csl"], out["plain"]):
        assert torch.equal(a["mask"], b["mask"]) and a["mask"].sum() > 0
        assert torch.allclose(a["xyz"], b["xyz"], atol=1e-2)
        assert torch.equal(a["image"], b["image"])


def test_negatives_are_other_objects_crops_that_show_only_the_own_object(tmp_path):
    """data.negatives: a per-object network also sees crops centred on other objects; their targets
    are the network's own object's pixels in the crop (its instance in the same image, however little
    visible), else empty, so its segmentation learns to leave other parts. The draw is reproducible."""
    from _train_tiny import make_tiny_dataset

    root = make_tiny_dataset(tmp_path / "ds", n_images=8, per_image=3)
    data = DataConfig(dataset=str(root), workers=0, negatives=0.4, min_visib_fract=0.9)
    insts = D.index_instances(data, "csl")
    everything = D.index_instances(dataclasses.replace(data, min_visib_fract=0.0), "csl")
    specs = D.object_symmetries(data, everything)
    own = [i for i in insts if i.obj_id == 1]
    companions = [i for i in everything if i.obj_id == 1]
    others = [i for i in insts if i.obj_id != 1]
    assert 0 < len(own) < len(companions)  # some of object 1's instances are too hidden to train on
    neg = D.choose_negatives(own, others, 0.4, seed=3)
    assert len(neg) == min(len(others), round(len(own) * 0.4 / 0.6)) > 0 and all(i.obj_id != 1 for i in neg)
    assert neg == D.choose_negatives(own, others, 0.4, seed=3)
    assert D.choose_negatives(own, others, 0.0, seed=3) == []
    crop = CropConfig(input_size=32, scale_mean=3.0, scale_std=0.0, shift_std=0.0)  # wide: neighbours show
    ds = D.CropDataset(own, [1], specs, "csl", data, crop, AugmentConfig(), seed=3, train=False, negatives=neg,
                       companions=companions)
    assert len(ds) == len(own) + len(neg)
    batch = ds.batch(list(range(len(ds))))
    assert (batch["obj_index"] == 0).all()
    images = {(i.scene_id, i.im_id): i for i in companions}
    trained = {(i.im_id, i.gt_id) for i in own}
    seen = {"empty": 0, "own": 0, "hidden": 0}
    for p in range(len(ds)):
        inst = ds.instance_at(p)
        if inst.obj_id == 1:
            assert batch["mask"][p].sum() > 0
            continue
        companion = images.get((inst.scene_id, inst.im_id))
        # What the negative shows: its own crop, with the targets of the own instance cut at that crop.
        centred = D.CropDataset([inst], [inst.obj_id], specs, "csl", data, crop, AugmentConfig(), seed=3,
                                train=False)[0]
        assert torch.equal(batch["image"][p], centred["image"])
        if companion is None:
            assert batch["mask"][p].sum() == 0 and batch["star"][p].abs().sum() == 0
            seen["empty"] += 1
        else:
            raw = D.cut_crops(companion, [D.crop_box(inst, crop)], "csl", specs[1], 32, False)[0]
            assert torch.equal(batch["mask"][p], torch.from_numpy(raw["mask"].astype(np.float32)))
            assert torch.allclose(batch["R_m2c"][p], torch.from_numpy(companion.R_m2c).float())
            seen["own"] += int(raw["mask"].any())
            seen["hidden"] += int(raw["mask"].any() and (companion.im_id, companion.gt_id) not in trained)
    assert seen["empty"] > 0 and seen["own"] > 0 and seen["hidden"] > 0
