"""The 1-DoF toy study: losses (Eqs. 3-9), the scene, angle recovery, and `cslpose toy --quick`."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from cslpose_cli.cli import app
from cslpose_cli.toy import data, losses
from cslpose_cli.toy.study import (ROW_BY_KEY, StudyConfig, angles_from_images, lookup_table, pixel_errors,
                                   targets, train_run)

N = 6
THETA = 2 * math.pi / N
SCENE = data.ToyScene()


def _rot(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s], [s, c]])


# ------------------------------------------------------------------------------------------ losses
def test_angle_mos_ae_matches_naive_min_over_k():
    g = torch.Generator().manual_seed(0)
    y = torch.rand(50, generator=g, dtype=torch.float64) * 2 * math.pi
    y_hat = (torch.rand(50, generator=g, dtype=torch.float64) - 0.5) * 20
    naive = torch.stack([(y - y_hat[:] + k * THETA).abs() for k in range(-40, 41)]).amin(0)
    assert torch.allclose(losses.angle_mos_ae(y_hat[:, None], y, N), naive, atol=1e-9)
    # a symmetric equivalent costs nothing, the plain ae does not forgive it
    assert losses.angle_mos_ae((y + 2 * THETA)[:, None], y, N).max() < 1e-9
    assert losses.ae((y + 2 * THETA)[:, None], y).min() > 2


def test_vector_losses_match_naive():
    rng = np.random.default_rng(1)
    a = rng.uniform(0, 2 * np.pi, 20)
    y = np.stack([np.cos(a), np.sin(a)], -1)
    y_hat = rng.normal(size=(20, 2))
    naive = np.min([np.linalg.norm(y @ _rot(k * THETA).T - y_hat, axis=-1) for k in range(N)], axis=0)
    got = losses.vector_mos_ae(torch.from_numpy(y_hat), torch.from_numpy(y), N).numpy()
    np.testing.assert_allclose(got, naive, atol=1e-6)
    np.testing.assert_allclose(losses.vector_ae(torch.from_numpy(y_hat), torch.from_numpy(y)).numpy(),
                               np.linalg.norm(y - y_hat, axis=-1), atol=1e-6)


def test_pmos_le_imos_and_equal_when_consistent():
    rng = np.random.default_rng(2)
    p = data.object_points(SCENE, rng.uniform(0, 2 * np.pi, 8))  # (8, W, 2)
    noisy = p + rng.normal(scale=0.05, size=p.shape)
    # each pixel of `mixed` is on its own random equivalent
    k = rng.integers(0, N, size=p.shape[:2])
    mixed = np.einsum("nwij,nwj->nwi", np.stack([_rot(kk * THETA) for kk in k.ravel()]).reshape(*k.shape, 2, 2), noisy)
    t = lambda x: torch.from_numpy(x)  # noqa: E731
    pm, im = losses.pmos_mae(t(mixed), t(p), N), losses.imos_mae(t(mixed), t(p), N)
    assert torch.all(pm <= im + 1e-9) and torch.all(im > pm + 0.5)
    consistent = noisy @ _rot(3 * THETA).T  # one equivalent for the whole image
    np.testing.assert_allclose(losses.pmos_mae(t(consistent), t(p), N), losses.imos_mae(t(consistent), t(p), N), atol=1e-9)
    assert losses.image_mae(t(p), t(p)).max() < 1e-5


def test_star_identifies_equivalents_and_only_them():
    p = data.object_points(SCENE, np.array([0.3]))
    np.testing.assert_allclose(data.star_points(p @ _rot(THETA).T, N), data.star_points(p, N), atol=1e-12)
    assert np.abs(data.star_points(p @ _rot(THETA / 2).T, N) - data.star_points(p, N)).max() > 1


# ------------------------------------------------------------------------------------------- scene
def test_scene_symmetry_and_geometry():
    a = np.array([0.2, 1.1])
    img, img_theta = data.render(SCENE, a), data.render(SCENE, a + THETA)
    np.testing.assert_allclose(img, img_theta, atol=1e-5)
    for frac in (1 / 2, 1 / 3):  # no shorter period
        assert np.abs(data.render(SCENE, a + frac * THETA) - img).max() > 0.05
    p = data.object_points(SCENE, a)
    np.testing.assert_allclose(np.linalg.norm(p, axis=-1), 1.0)
    assert abs(data.pixel_beta(SCENE)[SCENE.center_pixel] + math.pi / 2) < 0.05
    assert len(data.train_angles()) == 360 and len(data.test_angles()) == 1800


# ------------------------------------------------------------------------------------ angle recovery
@pytest.mark.parametrize("key", ["csl_image_mae", "po_imos_mae", "po_pmos_mae"])
def test_perfect_image_gives_zero_angle_error(key):
    row = ROW_BY_KEY[key]
    alpha = np.random.default_rng(3).uniform(0, 2 * np.pi, 200)  # off the table's grid
    gt = targets(row, SCENE, alpha)
    got = angles_from_images(gt, lookup_table(row, SCENE))
    assert data.mod_diff(got, alpha, THETA).max() < 2e-5
    assert pixel_errors(row, SCENE, gt, gt)["image"].max() < 1e-12


def test_pmos_lookup_and_pixel_error_forgive_mixed_equivalents():
    alpha = np.random.default_rng(4).uniform(0, 2 * np.pi, 50)
    p = data.object_points(SCENE, alpha)
    mixed = p.copy()
    mixed[:, : SCENE.width // 2] = p[:, : SCENE.width // 2] @ _rot(2 * THETA).T  # left half on another equivalent
    pm = angles_from_images(mixed, lookup_table(ROW_BY_KEY["po_pmos_mae"], SCENE))
    assert data.mod_diff(pm, alpha, THETA).max() < 2e-5
    pe = pixel_errors(ROW_BY_KEY["po_pmos_mae"], SCENE, mixed, p)
    assert pe["image"].max() < 1e-9 and pe["image_pixel_min"].max() < 1e-9
    assert pe["image_consistent"].min() > 0.4  # half the pixels sit on the wrong equivalent
    assert pixel_errors(ROW_BY_KEY["po_imos_mae"], SCENE, mixed, p)["image"].min() > 0.4


def test_noisy_csl_image_angle_is_accurate():
    alpha = np.random.default_rng(5).uniform(0, 2 * np.pi, 300)
    row = ROW_BY_KEY["csl_image_mae"]
    noisy = targets(row, SCENE, alpha) + np.random.default_rng(6).normal(scale=0.01, size=(300, SCENE.width, 2))
    err = data.mod_diff(angles_from_images(noisy, lookup_table(row, SCENE)), alpha, THETA)
    assert err.mean() < 0.002  # 0.01 star noise per coordinate, averaged over 64 pixels


# --------------------------------------------------------------------------------------- training
def test_train_run_is_deterministic():
    cfg = StudyConfig(runs=1, steps_pose=5, steps_image=3)
    for key in ("csl_vector_ae", "csl_image_mae"):
        r1, a1 = train_run(key, 7, cfg)
        r2, a2 = train_run(key, 7, cfg)
        assert r1["final_train_loss"] == r2["final_train_loss"] and r1["angle_error"] == r2["angle_error"]
        np.testing.assert_array_equal(a1["pred_test"], a2["pred_test"])
    r3, _ = train_run("csl_image_mae", 8, cfg)  # another seed, another initialisation
    assert r3["final_train_loss"] != r1["final_train_loss"]


# ------------------------------------------------------------------------------------ the command
HEADER = "| output | loss | angle error (ours) | pixel error (ours) | angle error (paper) | pixel error (paper) |"


def test_cli_quick_study_table_checks_and_resume(tmp_path):
    out = tmp_path / "toy"
    runner = CliRunner()
    res = runner.invoke(app, ["toy", "--quick", "--out", str(out), "--jobs", "2"])
    assert res.exit_code == 0, res.output
    md = (out / "table1.md").read_text()
    main_table = md.split(HEADER, 1)[1].split("\n\n", 1)[0]
    assert HEADER in md and main_table.count("\n| ") == 7  # 7 rows under the header
    doc = json.loads((out / "runs.json").read_text())
    assert doc["schema"] == "cslpose.toy/1" and len(doc["runs"]) == 7 * 3 and len(doc["table"]) == 7
    table = {t["row"]: t for t in doc["table"]}
    for csl, mos in [("csl_vector_ae", "angle_mos_ae"), ("csl_vector_ae", "vector_mos_ae"),
                     ("csl_image_mae", "po_pmos_mae"), ("csl_image_mae", "po_imos_mae")]:
        assert table[csl]["angle_error"] < table[mos]["angle_error"], (csl, mos, table[csl], table[mos])
    for t in doc["table"]:  # the reported run is the median by final training loss
        losses_ = sorted(r["final_train_loss"] for r in doc["runs"] if r["row"] == t["row"])
        med = next(r for r in doc["runs"] if r["row"] == t["row"] and r["seed"] == t["median_seed"])
        assert med["final_train_loss"] == losses_[1]
        assert (t["pixel_error"] is None) == (t["group"] == "pose")
    for name in ["fig2.png", "fig2_inputs.png"] + [f"fig2_{k}.png" for k in table]:
        assert (out / name).stat().st_size > 10_000
    # rerun: every run is recorded, nothing is retrained, the same figures come out
    res2 = runner.invoke(app, ["toy", "--quick", "--out", str(out), "--no-plots"])
    said = " ".join(res2.output.split())  # rich wraps long lines
    assert res2.exit_code == 0 and "resuming: 21 runs recorded" in said and ", 0 to train" in said
    assert json.loads((out / "runs.json").read_text())["runs"] == doc["runs"]


def test_cli_rejects_unknown_row(tmp_path):
    res = CliRunner().invoke(app, ["toy", "--rows", "csl_vector_ae,bogus", "--out", str(tmp_path)])
    assert res.exit_code == 1 and "bogus" in res.output and "Traceback" not in res.output
    assert not (tmp_path / "runs.json").exists()
