"""``cslpose encode DATASET --split SPLIT``: object coordinates -> star/dash maps (NPZ per instance)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer

from . import app
from ._common import console, handle_errors, hold_lock, shard_tag, track, warn, warn_skips


@app.command("encode")
@handle_errors
def encode_cmd(
    dataset: Path = typer.Argument(..., help="BOP dataset folder with obj_coords/ maps (from render-gt)."),
    split: str = typer.Option(..., "--split", help="Split to encode, e.g. train_synth."),
    models: Optional[Path] = typer.Option(None, "--models", help="Folder with models_info.json (symmetries; "
                                          "default DATASET/models, else DATASET/models_eval)."),
    show: int = typer.Option(0, "--show", help="Write N pictures (image | star | dash) beside the NPZ files."),
    workers: int = typer.Option(0, "--workers", "-j", help="Worker processes (0 = one per core)."),
    shard: Optional[str] = typer.Option(None, "--shard", help="K/N: only every N-th scene, starting with the K-th "
                                        "(1-based), for cluster array jobs (as render-gt --shard)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Re-encode existing maps (default: keep, resume)."),
    strict: bool = typer.Option(False, "--strict", help="Exit 1 when an object-coordinate file could not be read "
                                "(default: skip it and record it in SPLIT/encode_skipped.json)."),
) -> None:
    """Encode star and dash maps for every GT instance: SPLIT/SCENE/csl/{im}_{gt}.npz.

    Star maps are invariant to the symmetry (check with --show: symmetric twins look the same).

    Dash maps are the object points rotated into each pixel's viewing-ray frame.

    An obj_coords file that cannot be read skips that instance (listed in
    DATASET/SPLIT/encode_skipped.json, a warning and a summary line); rerun after fixing it.
    """
    from ..encode import plan_encode, run_encode, write_pictures
    from ..batch import default_workers, parse_shard

    t0 = time.perf_counter()
    shard_kn = parse_shard(shard)
    plan = plan_encode(dataset, split, models_dir=models, overwrite=overwrite, shard=shard_kn)
    hold_lock(dataset / f".{split}.encode{shard_tag(shard_kn)}.lock", f"the maps of split {split}")
    n_workers = workers if workers > 0 else default_workers()
    # Encoding is light: more workers than images per second of work only adds start-up time.
    n_workers = 1 if plan.instances < 200 else n_workers
    done, skipped = 0, []
    for _, _, k, bad in track(run_encode(plan, n_workers), f"encoding {dataset / split}", total=len(plan.jobs)):
        done += k
        skipped += bad
    dt = time.perf_counter() - t0
    msg = f"{done} instances encoded, {plan.skipped} already encoded"
    if plan.missing_objcoords:
        msg += f", {plan.missing_objcoords} without object coordinates (skipped)"
    console.print(msg + f" ({dt:.1f} s)")
    if skipped:
        import json

        from ..errors import FormatError
        from ..fileio import write_text_atomic

        skipped.sort(key=lambda s: (s["scene_id"], s["im_id"], s["gt_id"]))
        side = dataset / split / "encode_skipped.json"
        write_text_atomic(side, json.dumps(skipped, indent=1))
        warn_skips([f"skipped {s['path']}: {s['reason']}" for s in skipped])
        warn(f"{len(skipped)} instance(s) skipped, see {side}")
        if strict:
            raise FormatError(f"{len(skipped)} instance(s) could not be encoded (--strict)", path=side)
    if show > 0:
        pics = write_pictures(dataset, split, show, models)
        console.print(f"{len(pics)} pictures written" + (f", e.g. {pics[0]}" if pics else ""))
