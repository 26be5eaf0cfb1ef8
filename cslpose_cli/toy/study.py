"""Training runs, metrics and the resumable study of Table I.

One *run* = one row of Table I trained from one seed: full-batch Adam on the 360 training images,
then the angle error (and, for image outputs, the pixel error) on the 1,800 test images.
A *study* = every requested row x ``runs`` seeds; per row the run with the median final training
loss is reported. Finished runs are recorded in ``runs.json`` (written after every run), so an
interrupted study resumes where it stopped.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import torch

from ..errors import ConfigError, FormatError
from ..fileio import atomic_path, write_text_atomic
from . import data, losses
from .models import ACTIVATIONS, EncoderDecoder, EncoderHead

SCHEMA = "cslpose.toy/1"


@dataclass(frozen=True)
class Row:
    """One row of Table I: key, output representation, loss, group, paper values (rad / radii)."""

    key: str
    output: str
    loss: str
    group: str  # "pose" (encoder-head CNN) or "image" (encoder/decoder with shortcuts)
    paper_angle: float
    paper_pixel: float | None = None


ROWS: tuple[Row, ...] = (
    Row("norm_angle_ae", "normalized angle", "ae", "pose", 0.0099),
    Row("angle_mos_ae", "angle", "mos-ae", "pose", 0.0378),
    Row("vector_mos_ae", "vector", "mos-ae", "pose", 0.0660),
    Row("csl_vector_ae", "csl vector", "ae", "pose", 0.0020),
    Row("po_pmos_mae", "p^O image", "pmos-mae", "image", 0.0092, 0.0703),
    Row("po_imos_mae", "p^O image", "imos-mae", "image", 0.0045, 0.0074),
    Row("csl_image_mae", "csl image", "mae", "image", 0.0005, 0.0029),
)
ROW_BY_KEY = {r.key: r for r in ROWS}
MOS_ROWS = {"pose": ("angle_mos_ae", "vector_mos_ae"), "image": ("po_pmos_mae", "po_imos_mae")}
CSL_ROWS = {"pose": "csl_vector_ae", "image": "csl_image_mae"}


@dataclass(frozen=True)
class StudyConfig:
    """Everything that determines the results (saved in runs.json; a change starts afresh)."""

    runs: int = 11  # seeds per row
    steps_pose: int = 600  # full-batch Adam steps per run, angle/vector rows (encoder-head CNN)
    steps_image: int = 800  # full-batch Adam steps per run, image rows (encoder/decoder)
    seed: int = 0  # run r of a row uses seed + r
    lr: float = 5e-3  # Adam learning rate, cosine-decayed to 0 over the steps
    widths_pose: tuple[int, ...] = (8, 16, 32, 32)  # channels per encoder level, encoder-head CNN
    widths_image: tuple[int, ...] = (16, 32, 32, 32)  # channels per level, encoder/decoder (and its decoder)
    hidden: int = 128  # width of the encoder-head's fully connected layers
    activation: str = "selu"  # after every conv / hidden layer (as the authors' networks)
    scene: data.ToyScene = field(default_factory=data.ToyScene)
    lookup_step: float = math.pi / 1800  # angle step of the precomputed object-point image table
    rows: tuple[str, ...] = tuple(r.key for r in ROWS)

    def __post_init__(self) -> None:
        for key in self.rows:
            if key not in ROW_BY_KEY:
                raise ConfigError(f"unknown row {key!r} (rows: {', '.join(ROW_BY_KEY)})", entry="rows")
        if self.runs < 1 or self.steps_pose < 1 or self.steps_image < 1:
            raise ConfigError("runs and steps must be >= 1")
        if self.activation not in ACTIVATIONS:
            raise ConfigError(f"unknown activation {self.activation!r} ({', '.join(ACTIVATIONS)})", entry="activation")
        for w in (self.widths_pose, self.widths_image):
            if self.scene.width % 2 ** (len(w) - 1):
                raise ConfigError("scene width must be divisible by 2**(levels - 1)", entry="widths")

    def result_dict(self) -> dict:
        """The settings that change a run's result (not runs/rows, which only select runs)."""
        d = dataclasses.asdict(self)
        d.pop("runs"), d.pop("rows")
        d["widths_pose"], d["widths_image"] = list(self.widths_pose), list(self.widths_image)
        return d

    def steps_for(self, row: Row) -> int:
        return self.steps_image if row.group == "image" else self.steps_pose

    def result_hash(self) -> str:
        return hashlib.sha1(json.dumps(self.result_dict(), sort_keys=True).encode()).hexdigest()[:12]


QUICK = {"runs": 3, "steps_pose": 150, "steps_image": 200}  # --quick: same code path, ~1/4 the work


def study_config(quick: bool = False, runs: int | None = None, steps: int | None = None, seed: int = 0,
                 rows: tuple[str, ...] | None = None) -> StudyConfig:
    """The study's configuration: the defaults (or the quick ones), then the given overrides.

    steps: if given, the steps of both groups.
    """
    kw: dict = dict(QUICK) if quick else {}
    if runs is not None:
        kw["runs"] = runs
    if steps is not None:
        kw["steps_pose"] = kw["steps_image"] = steps
    if rows is not None:
        kw["rows"] = tuple(rows)
    return StudyConfig(seed=seed, **kw)


# ----------------------------------------------------------------------------------------- targets
def targets(row: Row, scene: data.ToyScene, alpha: np.ndarray) -> np.ndarray:
    """Ground-truth output of ``row`` at disc angles ``alpha`` ``(N,)``: ``(N,)``, ``(N, 2)`` or ``(N, W, 2)``."""
    n, theta = scene.order, scene.theta
    if row.key == "norm_angle_ae":
        return np.mod(alpha, theta)
    if row.key == "angle_mos_ae":
        return np.asarray(alpha, np.float64)
    if row.key == "vector_mos_ae":
        return np.stack([np.cos(alpha), np.sin(alpha)], -1)
    if row.key == "csl_vector_ae":
        return np.stack([np.cos(n * alpha), np.sin(n * alpha)], -1)
    p_obj = data.object_points(scene, alpha)
    return data.star_points(p_obj, n) if row.key == "csl_image_mae" else p_obj


def loss_fn(row: Row, order: int) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """The row's per-sample loss ``(y_hat, y) -> (B,)``."""
    return {
        "norm_angle_ae": losses.ae,
        "angle_mos_ae": lambda yh, y: losses.angle_mos_ae(yh, y, order),
        "vector_mos_ae": lambda yh, y: losses.vector_mos_ae(yh, y, order),
        "csl_vector_ae": losses.vector_ae,
        "po_pmos_mae": lambda yh, y: losses.pmos_mae(yh, y, order),
        "po_imos_mae": lambda yh, y: losses.imos_mae(yh, y, order),
        "csl_image_mae": losses.image_mae,
    }[row.key]


def make_model(row: Row, cfg: StudyConfig) -> torch.nn.Module:
    """The group's network for ``row`` (freshly initialised from torch's current RNG state)."""
    if row.group == "image":
        return EncoderDecoder(2, cfg.widths_image, cfg.activation)
    out_dim = 1 if row.key in ("norm_angle_ae", "angle_mos_ae") else 2
    return EncoderHead(out_dim, cfg.scene.width, cfg.widths_pose, cfg.hidden, cfg.activation)


# ------------------------------------------------------------------------------ angle recovery
@dataclass(frozen=True)
class LookupTable:
    """Precomputed output images over one period of the disc angle, and how to compare with them.

    angles: ``(T,)`` rad, evenly spaced over ``[0, period)``; images: ``(T, W, 2)`` float64;
    per_pixel_min: compare each pixel with its nearest symmetric equivalent (the pmos distance);
    order: symmetry order n (for per_pixel_min).
    """

    angles: np.ndarray
    images: np.ndarray
    period: float
    per_pixel_min: bool = False
    order: int = 6


def lookup_table(row: Row, scene: data.ToyScene, step: float = math.pi / 1800) -> LookupTable:
    """The table an image row's outputs are compared with, using the row's own notion of distance.

    csl image: csl images over [0, theta) (they repeat after theta), plain squared distance.
    p^O image / imos: p^O images over a full turn, plain squared distance (the best entry is the best
    symmetric equivalent of the whole image, as in imos). p^O image / pmos: p^O images over
    [0, theta), each pixel compared with its nearest equivalent (as in pmos).
    """
    if row.group != "image":
        raise ConfigError(f"row {row.key} has no image output")
    star, pmos = row.key == "csl_image_mae", row.key == "po_pmos_mae"
    period = scene.theta if (star or pmos) else 2.0 * math.pi
    angles = data.angle_grid(step, period)
    p_obj = data.object_points(scene, angles)
    images = data.star_points(p_obj, scene.order) if star else p_obj
    return LookupTable(angles, images, period, per_pixel_min=pmos, order=scene.order)


def _distances(pred: np.ndarray, cand: np.ndarray, per_pixel_min: bool, order: int) -> np.ndarray:
    """Summed squared pixel distances of predictions ``(n, W, 2)`` to candidates ``(n or 1, C, W, 2)``: ``(n, C)``.

    With ``per_pixel_min`` each pixel's distance is to the nearest symmetric equivalent of the
    candidate's pixel (the candidates then hold unit object points, as p^O images do):
    min_k |Rot(k theta) y - y_hat|^2 = 1 + |y_hat|^2 - 2 |y_hat| cos(d), d = their angle difference
    reduced modulo theta into [-theta/2, theta/2].
    """
    if not per_pixel_min:
        return ((pred[:, None] - cand) ** 2).sum((-1, -2))
    theta = 2.0 * math.pi / order
    phi = np.arctan2(cand[..., 1], cand[..., 0])  # (n|1, C, W)
    psi = np.arctan2(pred[..., 1], pred[..., 0])[:, None]  # (n, 1, W)
    r = np.linalg.norm(pred, axis=-1)[:, None]
    d = np.mod(psi - phi + 0.5 * theta, theta) - 0.5 * theta
    return (1.0 + r * r - 2.0 * r * np.cos(d)).sum(-1)


def angles_from_images(pred: np.ndarray, table: LookupTable, coarse: int = 10, chunk: int = 128) -> np.ndarray:
    """Disc angle of each predicted image by comparison with the table, with interpolation.

    pred: ``(N, W, 2)`` predicted images (the table's representation). Search: every ``coarse``-th
    table entry first, then every entry within one coarse step of the best; the best entry by the
    summed squared pixel distance is refined by a parabola through it and its two neighbours
    (circularly). Returns ``(N,)`` float64 angles in rad within ``[0, period)``.
    """
    pred = np.asarray(pred, np.float64)
    T = len(table.angles)
    step = table.period / T
    coarse = max(1, min(coarse, T // 4))
    tab_coarse = table.images[::coarse][None]  # (1, Tc, W, 2)
    offsets = np.arange(-coarse - 1, coarse + 2)  # fine candidates (+1 each side for the parabola)
    out = np.empty(len(pred))
    for s in range(0, len(pred), chunk):
        p = pred[s:s + chunk]
        jc = _distances(p, tab_coarse, table.per_pixel_min, table.order).argmin(1) * coarse
        idx = (jc[:, None] + offsets[None]) % T  # (n, C)
        d = _distances(p, table.images[idx], table.per_pixel_min, table.order)
        best = d[:, 1:-1].argmin(1) + 1
        rows = np.arange(len(p))
        e_m, e_0, e_p = d[rows, best - 1], d[rows, best], d[rows, best + 1]
        curv = e_m - 2.0 * e_0 + e_p
        off = np.where(curv > 0, 0.5 * (e_m - e_p) / np.where(curv > 0, curv, 1.0), 0.0)
        out[s:s + chunk] = np.mod(table.angles[idx[rows, best]] + np.clip(off, -0.5, 0.5) * step, table.period)
    return out


def decode_angles(row: Row, scene: data.ToyScene, pred: np.ndarray, table: LookupTable | None = None) -> np.ndarray:
    """Disc angle (rad) represented by network outputs ``pred`` of ``row``: ``(N,)`` float64."""
    pred = np.asarray(pred, np.float64)
    if row.key in ("norm_angle_ae", "angle_mos_ae"):
        return pred.reshape(-1)
    if row.key == "vector_mos_ae":
        return np.arctan2(pred[:, 1], pred[:, 0])
    if row.key == "csl_vector_ae":
        return np.arctan2(pred[:, 1], pred[:, 0]) / scene.order
    return angles_from_images(pred, table if table is not None else lookup_table(row, scene))


def pixel_errors(row: Row, scene: data.ToyScene, pred: np.ndarray, gt: np.ndarray) -> dict[str, np.ndarray]:
    """Pixel errors (Euclidean distance, disc radii) of image outputs ``pred``, ``gt`` ``(N, W, 2)``.

    Returns ``per_pixel`` ``(N, W)`` and ``image`` ``(N,)`` (its mean over pixels) measured the row's
    own way: csl image: |y_i - y_hat_i| (star space); p^O / imos: against the symmetric
    equivalent of the whole GT image that fits best; p^O / pmos: each pixel against its nearest
    equivalent. For p^O rows also ``image_consistent`` (the imos way) and ``image_pixel_min``
    (the pmos way), ``(N,)``.
    """
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    if row.key == "csl_image_mae":
        e = np.linalg.norm(pred - gt, axis=-1)
        return {"image": e.mean(1), "per_pixel": e}
    R = losses.rotations(scene.order, torch.float64).numpy()
    eq = np.einsum("kij,nwj->nkwi", R, gt)
    e = np.linalg.norm(eq - pred[:, None], axis=-1)  # (N, n, W)
    consistent = e[np.arange(len(e)), e.mean(2).argmin(1)]  # (N, W)
    pixel_min = e.min(1)
    per_pixel = pixel_min if row.key == "po_pmos_mae" else consistent
    return {"image": per_pixel.mean(1), "per_pixel": per_pixel,
            "image_consistent": consistent.mean(1), "image_pixel_min": pixel_min.mean(1)}


# ----------------------------------------------------------------------------------------- one run
def _tensor_inputs(scene: data.ToyScene, alpha: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(data.render(scene, alpha) - 0.5)[:, None]


def train_run(row_key: str, seed: int, cfg: StudyConfig) -> tuple[dict, dict[str, np.ndarray]]:
    """Train one row from one seed; return its record (figures) and its test predictions.

    Deterministic for (row, seed, cfg) (one torch thread is used for the numerics).
    Returns ``(record, arrays)``; arrays: ``pred_test`` / ``pred_train`` (raw outputs, float32),
    ``per_pixel`` (image rows: ``(N_test, W)`` pixel errors, the row's own way),
    ``alpha_hat_test`` / ``alpha_hat_train`` (decoded angles, rad), ``loss_curve`` (every 10th step).
    """
    row = ROW_BY_KEY[row_key]
    scene = cfg.scene
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    a_train, a_test = data.train_angles(), data.test_angles()
    x_train, x_test = _tensor_inputs(scene, a_train), _tensor_inputs(scene, a_test)
    y_train = torch.from_numpy(targets(row, scene, a_train)).float()
    lfn = loss_fn(row, scene.order)

    torch.manual_seed(seed)
    model = make_model(row, cfg)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    n_steps = cfg.steps_for(row)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 * (1.0 + math.cos(math.pi * min(s, n_steps) / n_steps)))
    curve = []
    for step in range(n_steps):
        opt.zero_grad(set_to_none=True)
        loss = lfn(model(x_train), y_train).mean()
        loss.backward()
        opt.step()
        sched.step()
        if step % 10 == 0:
            curve.append(loss.item())
    model.eval()
    with torch.no_grad():
        out_train = model(x_train)
        final_loss = lfn(out_train, y_train).mean().item()
        out_test = model(x_test).numpy()
    out_train = out_train.numpy()
    train_s = time.perf_counter() - t0

    table = lookup_table(row, scene, cfg.lookup_step) if row.group == "image" else None
    ah_test = decode_angles(row, scene, out_test, table)
    ah_train = decode_angles(row, scene, out_train, table)
    err_test = data.mod_diff(ah_test, a_test, scene.theta)
    err_train = data.mod_diff(ah_train, a_train, scene.theta)
    record = {
        "row": row.key, "seed": int(seed), "steps": n_steps,
        "final_train_loss": final_loss,
        "angle_error": float(err_test.mean()),
        "angle_error_median": float(np.median(err_test)),
        "angle_error_max": float(err_test.max()),
        "angle_error_train": float(err_train.mean()),
        "outlier_fraction": float((err_test > 0.1 * scene.theta).mean()),
        "pixel_error": None,
        "train_seconds": round(train_s, 2),
    }
    arrays: dict[str, np.ndarray] = {}
    if row.group == "image":
        pe = pixel_errors(row, scene, out_test, targets(row, scene, a_test))
        record["pixel_error"] = float(pe["image"].mean())
        arrays["per_pixel"] = pe["per_pixel"].astype(np.float32)
        if row.key != "csl_image_mae":
            record["pixel_error_consistent"] = float(pe["image_consistent"].mean())
            record["pixel_error_pixel_min"] = float(pe["image_pixel_min"].mean())
            strict = lookup_table(ROW_BY_KEY["po_imos_mae"], scene, cfg.lookup_step)
            a_strict = angles_from_images(out_test, strict)
            record["angle_error_consistent"] = float(data.mod_diff(a_strict, a_test, scene.theta).mean())
    arrays["pred_test"] = out_test.astype(np.float32)
    arrays["pred_train"] = out_train.astype(np.float32)
    arrays["alpha_hat_test"], arrays["alpha_hat_train"] = ah_test, ah_train
    arrays["loss_curve"] = np.asarray(curve, np.float32)
    return record, arrays


# ------------------------------------------------------------------------------------------- study
def _worker(args: tuple[str, int, StudyConfig, str]) -> dict:
    """Process-pool entry point: train one run, save its arrays to ``npz_path``, return the record."""
    row_key, seed, cfg, npz_path = args
    record, arrays = train_run(row_key, seed, cfg)
    save_arrays(Path(npz_path), arrays)
    return record


def save_arrays(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write a run's arrays (compressed NPZ, atomically)."""
    with atomic_path(path) as tmp:
        np.savez_compressed(tmp, **arrays)


def median_run(records: list[dict]) -> dict:
    """The run with the median final training loss (the lower median for an even count)."""
    ordered = sorted(records, key=lambda r: (r["final_train_loss"], r["seed"]))
    return ordered[(len(ordered) - 1) // 2]


class ToyStudy:
    """The resumable study in ``out_dir``: ``runs.json``, ``runs/*.npz``, ``table1.md``, PNGs.

    Usage: ``study = ToyStudy(cfg, out_dir)``; iterate ``study.run(jobs)`` (yields each finished
    run's record; ``study.pending`` says how many there are), then ``study.finish()``.
    """

    def __init__(self, cfg: StudyConfig, out_dir: Path):
        self.cfg = cfg
        self.out_dir = Path(out_dir)
        self.json_path = self.out_dir / "runs.json"
        self.discarded = 0  # runs of an earlier, different configuration found in runs.json
        self.records: dict[tuple[str, int], dict] = {}
        if self.json_path.exists():
            try:
                doc = json.loads(self.json_path.read_text(encoding="utf-8"))
                runs = doc["runs"]
                same = doc.get("schema") == SCHEMA and doc.get("config_hash") == cfg.result_hash()
            except (json.JSONDecodeError, KeyError, TypeError) as err:
                raise FormatError(f"not a toy-study record ({err}); delete it to start afresh", path=self.json_path)
            if same:
                self.records = {(r["row"], int(r["seed"])): r for r in runs}
            else:
                self.discarded = len(runs)
        self.seeds = [cfg.seed + r for r in range(cfg.runs)]
        todo = [(k, s) for k in cfg.rows for s in self.seeds if (k, s) not in self.records]
        # seed by seed (an interrupted study has every row), the slow image runs first within a seed
        self.todo = sorted(todo, key=lambda ks: (ks[1], ROW_BY_KEY[ks[0]].group != "image"))

    @property
    def pending(self) -> int:
        return len(self.todo)

    def npz_path(self, row_key: str, seed: int) -> Path:
        return self.out_dir / "runs" / f"{row_key}_seed{seed}.npz"

    def _write_json(self) -> None:
        runs = sorted(self.records.values(), key=lambda r: ([x.key for x in ROWS].index(r["row"]), r["seed"]))
        doc = {"schema": SCHEMA, "config_hash": self.cfg.result_hash(), "config": self.cfg.result_dict(),
               "runs": runs, "table": self.table_rows()}
        write_text_atomic(self.json_path, json.dumps(doc, indent=1) + "\n")

    def run(self, jobs: int = 1) -> Iterator[dict]:
        """Train every pending run (``jobs`` processes); yield each record when it is recorded."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        tasks = [(k, s, self.cfg, str(self.npz_path(k, s))) for k, s in self.todo]
        if jobs <= 1:
            results = (_worker(t) for t in tasks)
            for rec in results:
                yield self._record(rec)
            return
        import concurrent.futures as cf
        import multiprocessing as mp

        with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
            futures = [pool.submit(_worker, t) for t in tasks]
            try:
                for fut in cf.as_completed(futures):
                    yield self._record(fut.result())
            except BaseException:
                for f in futures:
                    f.cancel()
                raise

    def _record(self, rec: dict) -> dict:
        self.records[(rec["row"], rec["seed"])] = rec
        self.todo = [ks for ks in self.todo if ks != (rec["row"], rec["seed"])]
        self._write_json()
        return rec

    def row_records(self, key: str) -> list[dict]:
        return [self.records[(key, s)] for s in self.seeds if (key, s) in self.records]

    def table_rows(self) -> list[dict]:
        """One entry per requested row with finished runs: the median run's figures + the paper's."""
        out = []
        for key in self.cfg.rows:
            recs = self.row_records(key)
            if not recs:
                continue
            row, med = ROW_BY_KEY[key], median_run(recs)
            out.append({"row": key, "output": row.output, "loss": row.loss, "group": row.group,
                        "runs": len(recs), "median_seed": med["seed"],
                        "angle_error": med["angle_error"], "pixel_error": med["pixel_error"],
                        "paper_angle_error": row.paper_angle, "paper_pixel_error": row.paper_pixel,
                        "angle_error_all_runs": sorted(r["angle_error"] for r in recs),
                        "outlier_fraction": med["outlier_fraction"],
                        "runs_with_outliers": sum(r["outlier_fraction"] > 0 for r in recs)})
        return out

    def finish(self, plots: bool = True) -> dict:
        """Write runs.json, table1.md and (``plots``) the PNGs; return a summary.

        A missing NPZ of a median run (e.g. in a fresh clone, where only runs.json is committed) is
        recomputed by retraining that run (deterministic).
        """
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._write_json()
        table = self.table_rows()
        write_text_atomic(self.out_dir / "table1.md", table_markdown(table, self.cfg))
        written = [self.json_path, self.out_dir / "table1.md"]
        if plots and table:
            from . import plots as P

            results = []
            for t in table:
                npz = self.npz_path(t["row"], t["median_seed"])
                if not npz.exists():
                    _worker((t["row"], t["median_seed"], self.cfg, str(npz)))
                with np.load(npz) as z:
                    arrays = {k: z[k] for k in z.files}
                row = ROW_BY_KEY[t["row"]]
                results.append({"key": row.key, "output": row.output, "loss": row.loss, "group": row.group,
                                "record": self.records[(t["row"], t["median_seed"])], "arrays": arrays})
            scene = self.cfg.scene
            written.append(P.save_inputs_figure(self.out_dir / "fig2_inputs.png", scene))
            for r in results:
                written.append(P.save_row_figure(self.out_dir / f"fig2_{r['key']}.png", scene, r))
            written.append(P.save_overview(self.out_dir / "fig2.png", scene, results))
        return {"table": table, "written": written, "checks": group_checks(table)}


def group_checks(table: list[dict]) -> dict[str, bool]:
    """Whether each group's csl row has a lower angle error than each mos row of that group."""
    by_key = {t["row"]: t for t in table}
    checks = {}
    for group, csl in CSL_ROWS.items():
        for mos in MOS_ROWS[group]:
            if csl in by_key and mos in by_key:
                checks[f"{csl} < {mos}"] = by_key[csl]["angle_error"] < by_key[mos]["angle_error"]
    return checks


def _fmt(v: float | None, digits: int = 4) -> str:
    return "" if v is None else f"{v:.{digits}f}"


def table_markdown(table: list[dict], cfg: StudyConfig) -> str:
    """Table I as Markdown: ours (median run of ``runs`` seeds) beside the paper's values."""
    lines = [
        "# Table I: 1-DoF toy study (ours vs. the paper)",
        "",
        f"Median run (by final training loss) of the runs of each row (seeds {cfg.seed}..{cfg.seed + cfg.runs - 1}); "
        f"{cfg.steps_pose} (angle/vector rows) and {cfg.steps_image} (image rows) full-batch Adam steps "
        "per run. Angle error: mean absolute difference modulo theta = pi/3 over the 1,800 test angles, "
        "in rad. Pixel error: mean per-pixel Euclidean error of the output image in disc radii (unit "
        "disc; csl image in star space, p^O / pmos per pixel against its nearest equivalent, p^O / imos "
        "against the best equivalent of the whole image).",
        "",
        "| output | loss | angle error (ours) | pixel error (ours) | angle error (paper) | pixel error (paper) |",
        "|---|---|---|---|---|---|",
    ]
    for t in table:
        lines.append(f"| {t['output']} | {t['loss']} | {_fmt(t['angle_error'], 5)} | {_fmt(t['pixel_error'], 5)} | "
                     f"{_fmt(t['paper_angle_error'])} | {_fmt(t['paper_pixel_error'])} |")
    lines += ["", "Spread over the runs of each row (angle error in rad; outliers: test angles with an error "
              "above theta/10, i.e. transitions):", "",
              "| output | loss | runs | min | median run | max | outliers (median run) | runs with outliers |",
              "|---|---|---|---|---|---|---|---|"]
    for t in table:
        a = t["angle_error_all_runs"]
        lines.append(f"| {t['output']} | {t['loss']} | {t['runs']} | {a[0]:.5f} | {t['angle_error']:.5f} | {a[-1]:.5f} | "
                     f"{100 * t['outlier_fraction']:.2f} % | {t['runs_with_outliers']} |")
    short = [f"{t['output']} / {t['loss']}: {t['runs']}" for t in table if t["runs"] < cfg.runs]
    if short:
        lines += ["", f"Unfinished: only these rows' runs of the {cfg.runs} planned are recorded: " + "; ".join(short) + "."]
    lines += ["", f"Config hash {cfg.result_hash()}; every run's figures are in runs.json.", ""]
    return "\n".join(lines)
