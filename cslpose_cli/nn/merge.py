"""Joining finished pose runs of disjoint objects into one run folder: ``cslpose merge RUN... --out RUN``.

One network per object is the unit a cluster spreads: ``cslpose train CONFIG --objects 7 --out
runs/obj7`` on each machine (``examples/train-array.sh``), then one merge. The merged folder is a
run like any other (``infer``, ``export``, ``eval``, ``demo --model`` take it): its config.yaml is
the runs' config with ``data.objects`` their union and ``out`` the new folder, its run.json lists
every network, and each network's folder (checkpoint.pt, metrics.jsonl, curves.png) is copied as
it is. The runs must agree in everything but their objects and where they ran
(:data:`MAY_DIFFER`), train one network per object, and be finished; they must not share an
object. ``scripts/ship_demo_run.py`` ships the demo's runs through the same join.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import yaml

from ..config import TrainRunConfig, load_yaml, to_dict
from ..errors import ConfigError, FormatError
from ..training.checkpoint import save_checkpoint
from ..training.run_folder import flat_keys, read_run_info
from .run import RUN_SCHEMA, checkpoint_path, read_checkpoint
from .train import RESUMABLE_CHANGES

#: Config keys in which the runs may differ: their objects, and where and how fast they ran.
MAY_DIFFER = frozenset(RESUMABLE_CHANGES | {"data.objects", "train.precision"})
#: run.json keys in which the runs may differ (the precision follows each machine's hardware).
INFO_MAY_DIFFER = frozenset({"networks", "precision"})
#: What is copied of each network's folder (beside checkpoint.pt).
NETWORK_FILES = ("metrics.jsonl", "curves.png")


@dataclass
class MergePlan:
    """The runs as one: ``config`` (config.yaml's dict), ``info`` (run.json's) and, per network
    name, the run folder that holds it."""

    config: dict
    info: dict
    sources: dict[str, Path]


def _read_run(run: Path) -> tuple[dict, dict]:
    if not run.is_dir():
        raise FormatError("not a run folder", path=run)
    try:
        info = json.loads((run / "run.json").read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        info = {}
    if info.get("schema") not in (None, RUN_SCHEMA):
        raise FormatError(f"a run of {info.get('schema')!r}, not a pose run: only pose runs merge", path=run)
    info = read_run_info(run, RUN_SCHEMA, "training run")
    return load_yaml(run / "config.yaml"), info


def _config_keys(config: dict) -> dict:
    """Every key of a saved config, with the defaults for keys it predates (as a resume reads it)."""
    return {**flat_keys(to_dict(TrainRunConfig())), **flat_keys(config)}


def plan_merge(runs: list[Path]) -> MergePlan:
    """Check that ``runs`` can be joined and say how; FormatError / ConfigError naming the run and
    what is wrong: not a pose run, one shared network, another config or kind of run, an object in
    two runs, a network that has not finished."""
    if not runs:
        raise ConfigError("no runs to merge")
    runs = [Path(r) for r in runs]
    read = [_read_run(r) for r in runs]
    (config0, info0), first = read[0], runs[0]
    keys0 = _config_keys(config0)
    owner: dict[int, Path] = {}
    sources: dict[str, Path] = {}
    for run, (config, info) in zip(runs, read):
        if info.get("share_objects"):
            raise ConfigError("one network shared by its objects (train.share_objects): merge joins runs of one "
                              "network per object", path=run / "run.json")
        keys = _config_keys(config)
        diff = sorted(k for k in set(keys) | set(keys0) if k not in MAY_DIFFER and keys.get(k) != keys0.get(k))
        if diff:
            shown = ", ".join(f"{k} ({keys.get(k)!r} here, {keys0.get(k)!r} in {first})" for k in diff[:3])
            raise ConfigError(f"differs from the first run's config in {shown}{' ...' if len(diff) > 3 else ''}; "
                              "runs merge only when they differ in their objects and where they ran",
                              path=run / "config.yaml")
        other = {k: v for k, v in info.items() if k not in INFO_MAY_DIFFER}
        if other != {k: v for k, v in info0.items() if k not in INFO_MAY_DIFFER}:
            raise ConfigError(f"not the same kind of run as {first} (method, input size, start weights)",
                              path=run / "run.json")
        for net in info["networks"]:
            for obj in net["objects"]:
                if obj in owner:
                    raise ConfigError(f"object {obj} is trained both here and in {owner[obj]}: the runs must "
                                      "train disjoint objects", path=run)
                owner[obj] = run
            ckpt = read_checkpoint(checkpoint_path(run, net["name"]))
            if not ckpt["finished"]:
                raise ConfigError(f"network {net['name']} has not finished (step {ckpt['step']} of "
                                  f"{ckpt['total_steps']}): finish it with cslpose train --resume",
                                  path=checkpoint_path(run, net["name"]))
            sources[net["name"]] = run
    networks = sorted((net for _, info in read for net in info["networks"]), key=lambda n: n["name"])
    config = dict(config0, data=dict(config0["data"], objects=sorted(owner)))
    return MergePlan(config, dict(info0, networks=networks), sources)


def write_run(plan: MergePlan, out: str | Path, rewrite: Callable[[Path], dict] | None = None) -> Path:
    """Write the planned run to ``out`` (made in a temporary folder beside it, then renamed: an
    interrupted merge leaves nothing half-written). Checkpoints are copied, or with ``rewrite``
    written as the dict it makes of each one's path (e.g. without the optimizer state). Refuses an
    ``out`` that holds anything."""
    out = Path(out).resolve()
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError("already exists and is not empty: merge into a new folder", path=out)
    tmp = out.with_name(f".{out.name}.merging")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        config = dict(plan.config, out=str(out))
        (tmp / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False), encoding="utf-8")
        (tmp / "run.json").write_text(json.dumps(plan.info, indent=2) + "\n", encoding="utf-8")
        for name, run in plan.sources.items():
            (tmp / name).mkdir()
            if rewrite is None:
                shutil.copy2(checkpoint_path(run, name), tmp / name / "checkpoint.pt")
            else:
                save_checkpoint(tmp / name / "checkpoint.pt", rewrite(checkpoint_path(run, name)))
            for f in NETWORK_FILES:
                if (run / name / f).is_file():
                    shutil.copy2(run / name / f, tmp / name / f)
        if out.exists():
            out.rmdir()
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out

