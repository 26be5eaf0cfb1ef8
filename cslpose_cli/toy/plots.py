"""Fig. 2-like pictures of the toy study (matplotlib, Agg backend, PNG files).

Conventions of the paper's Fig. 2: x = ground-truth disc angle (rad); cyan vertical lines = the
symmetry period theta; green = the ground truth and its symmetric equivalents; blue = the network's
prediction converted to an angle (test angles); red = the prediction on the training angles. Error
images: per-pixel error of the object-point image over angle (black = large).
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..fileio import atomic_path  # noqa: E402
from . import data  # noqa: E402

TWO_PI = 2.0 * math.pi
ERROR_VMAX = 0.1  # error images saturate (black) at 0.1 disc radii


def _period_lines(ax, theta: float, vertical_only: bool = True) -> None:
    for k in range(int(round(TWO_PI / theta)) + 1):
        ax.axvline(k * theta, color="c", lw=0.8, zorder=0)


def angle_panel(ax, scene: data.ToyScene, alpha_test: np.ndarray, hat_test: np.ndarray,
                alpha_train: np.ndarray, hat_train: np.ndarray, title: str) -> None:
    """Predicted angle (mod 2 pi) against the ground-truth angle, with symmetric equivalents."""
    n, theta = scene.order, scene.theta
    _period_lines(ax, theta)
    gt = np.mod(alpha_test[None] + theta * np.arange(n)[:, None], TWO_PI)
    ax.scatter(np.broadcast_to(alpha_test, gt.shape).ravel(), gt.ravel(), s=0.3, c="g", lw=0, label="GT + equivalents")
    ax.scatter(alpha_test, np.mod(hat_test, TWO_PI), s=1.5, c="b", lw=0, label="prediction (test)")
    ax.scatter(alpha_train, np.mod(hat_train, TWO_PI), s=2.5, c="r", lw=0, label="prediction (train)")
    ax.set_xlim(0, TWO_PI), ax.set_ylim(0, TWO_PI)
    ticks = [0, math.pi / 2, math.pi, 3 * math.pi / 2, TWO_PI]
    labels = ["0", "π/2", "π", "3π/2", "2π"]
    ax.set_xticks(ticks, labels), ax.set_yticks(ticks, labels)
    ax.set_xlabel("GT angle α (rad)"), ax.set_ylabel("predicted angle (rad)")
    ax.set_title(title, fontsize=9)


def error_image_panel(ax, scene: data.ToyScene, alpha_test: np.ndarray, per_pixel: np.ndarray, title: str):
    """Per-pixel error ``(N, W)`` (disc radii) over the test angles; black = large."""
    im = ax.imshow(per_pixel.T, aspect="auto", origin="lower", cmap="gray_r", vmin=0.0, vmax=ERROR_VMAX,
                   extent=(alpha_test[0], alpha_test[-1], -0.5, scene.width - 0.5), interpolation="nearest")
    _period_lines(ax, scene.theta)
    ax.set_xlim(0, TWO_PI)
    ax.set_xticks([0, math.pi, TWO_PI], ["0", "π", "2π"])
    ax.set_xlabel("GT angle α (rad)"), ax.set_ylabel("pixel")
    ax.set_title(title, fontsize=9)
    return im


def centre_pixel_angles(scene: data.ToyScene, pred: np.ndarray, star: bool) -> np.ndarray:
    """Disc angle implied by the centre pixel of predicted images ``(N, W, 2)`` (rad, mod 2 pi)."""
    c = pred[:, scene.center_pixel].astype(np.float64)
    phi = np.arctan2(c[:, 1], c[:, 0]) / (scene.order if star else 1)
    beta = data.pixel_beta(scene)[scene.center_pixel]
    return np.mod(beta - phi, TWO_PI)


def inputs_panels(ax_disc, ax_img, scene: data.ToyScene) -> None:
    """(a) the disc, its texture and the camera's rays; (b) the 1-D images over the angle."""
    phi = np.linspace(0, TWO_PI, 721)
    ax_disc.scatter(np.cos(phi), np.sin(phi), c=data.texture(phi, scene.order), cmap="gray", vmin=0, vmax=1, s=12, lw=0)
    ax_disc.add_patch(plt.Circle((0, 0), 1, fill=False, color="0.6", lw=0.5))
    cam = np.array([0.0, -scene.distance])
    beta = data.pixel_beta(scene)
    for b in beta[[0, scene.width // 4, scene.center_pixel, 3 * scene.width // 4, -1]]:
        ax_disc.plot([cam[0], math.cos(b)], [cam[1], math.sin(b)], color="orange", lw=0.6)
    ax_disc.plot(*cam, "ks", ms=6)
    for k in range(scene.order):
        a = k * scene.theta
        ax_disc.plot([0, math.cos(a)], [0, math.sin(a)], color="c", lw=0.6)
    ax_disc.set_aspect("equal"), ax_disc.set_xlim(-1.3, 1.3), ax_disc.set_ylim(-scene.distance - 0.3, 1.3)
    ax_disc.set_axis_off(), ax_disc.set_title("a) disc and line camera", fontsize=9)
    alpha = data.test_angles()
    img = data.render(scene, alpha)
    ax_img.imshow(img.T, aspect="auto", origin="lower", cmap="gray", vmin=0, vmax=1,
                  extent=(0, TWO_PI, -0.5, scene.width - 0.5), interpolation="nearest")
    _period_lines(ax_img, scene.theta)
    ax_img.set_xticks([0, math.pi, TWO_PI], ["0", "π", "2π"])
    ax_img.set_xlabel("disc angle α (rad)"), ax_img.set_ylabel("pixel")
    ax_img.set_title("b) 1-D images over α", fontsize=9)


def _title(result: dict) -> str:
    rec = result["record"]
    t = f"{result['output']} / {result['loss']}: angle err {rec['angle_error']:.4f} rad"
    if rec.get("pixel_error") is not None:
        t += f", px err {rec['pixel_error']:.4f}"
    return t


def row_panels(axes, scene: data.ToyScene, result: dict) -> None:
    """Draw one row's panels: one axes for angle outputs, two (error image, centre pixel) for images.

    result: ``{"key", "output", "loss", "group", "record", "arrays"}`` with arrays ``pred_test``,
    ``pred_train``, ``alpha_hat_test``, ``alpha_hat_train``, ``per_pixel`` (image rows).
    """
    a_test, a_train = data.test_angles(), data.train_angles()
    arr = result["arrays"]
    if result["group"] == "pose":
        angle_panel(axes[0], scene, a_test, arr["alpha_hat_test"], a_train, arr["alpha_hat_train"], _title(result))
        return
    star = result["key"] == "csl_image_mae"
    error_image_panel(axes[0], scene, a_test, arr["per_pixel"], _title(result))
    angle_panel(axes[1], scene, a_test, centre_pixel_angles(scene, arr["pred_test"], star),
                a_train, centre_pixel_angles(scene, arr["pred_train"], star), "centre pixel of the image output")


def save_row_figure(path: Path, scene: data.ToyScene, result: dict) -> Path:
    """One PNG for one row of Table I."""
    ncols = 1 if result["group"] == "pose" else 2
    fig, axes = plt.subplots(1, ncols, figsize=(4.2 * ncols, 4.0), squeeze=False)
    row_panels(list(axes[0]), scene, result)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return path


def save_overview(path: Path, scene: data.ToyScene, results: list[dict]) -> Path:
    """The whole Fig. 2: inputs, then the angle rows two per line, then one line per image row."""
    pose = [r for r in results if r["group"] == "pose"]
    image = [r for r in results if r["group"] == "image"]
    n_lines = 1 + math.ceil(len(pose) / 2) + len(image)
    fig, axes = plt.subplots(n_lines, 2, figsize=(8.4, 3.6 * n_lines), squeeze=False)
    inputs_panels(axes[0, 0], axes[0, 1], scene)
    line = 1
    for i, r in enumerate(pose):
        row_panels([axes[line + i // 2, i % 2]], scene, r)
    if len(pose) % 2:
        axes[line + len(pose) // 2, 1].set_axis_off()
    line += math.ceil(len(pose) / 2)
    for j, r in enumerate(image):
        row_panels(list(axes[line + j]), scene, r)
    handles, labels = axes[1, 0].get_legend_handles_labels() if pose else ([], [])
    if handles:
        fig.legend(handles, labels, loc="upper center", ncol=3, markerscale=6, fontsize=8, bbox_to_anchor=(0.5, 1.0))
    fig.tight_layout(rect=(0, 0, 1, 0.99))
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90)
    plt.close(fig)
    return path


def save_inputs_figure(path: Path, scene: data.ToyScene) -> Path:
    """Fig. 2 a/b alone."""
    fig, axes = plt.subplots(1, 2, figsize=(8.4, 4.0))
    inputs_panels(axes[0], axes[1], scene)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return path
