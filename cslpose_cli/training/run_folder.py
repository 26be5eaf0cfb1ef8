"""The run folder of a training and the rules for resuming it.

Every task's run folder (``cfg.out``) holds::

    OUT/config.yaml         the resolved config (written once, when the run starts)
    OUT/run.json            {"schema", ..., "networks": [{"name", ..., "budget"?}]} (the task's info;
                            "budget": the step count that train.minutes fixed, kept on --resume)
    OUT/NAME/checkpoint.pt  each network's latest checkpoint (:mod:`.checkpoint`)
    OUT/NAME/metrics.jsonl  and its metrics and curves (:mod:`.metrics`)
"""

from __future__ import annotations

import json
from pathlib import Path

from ..config import load_yaml, save_config, to_dict
from ..errors import ConfigError, FormatError
from ..fileio import write_text_atomic
from .dist import Dist


#: Keys that may differ between a run's saved config and the config it is resumed with, for every
#: task (a task adds its own): where it runs and how often it writes, not what it learns.
RESUMABLE_CHANGES = frozenset({"out", "data.workers", "data.prefetch", "train.device", "train.threads",
                               "train.log_every", "train.checkpoint_every", "train.compile"})
#: Runs of the other schema, for the error that names them.
RUN_KINDS = {"cslpose.run/1": "a pose run: pass it as --model", "cslpose.detector-run/1": "a detector run: pass it as --detector"}


def read_run_info(run_dir: Path, schema: str, kind: str) -> dict:
    """``run_dir/run.json`` of a run of ``schema`` (``kind`` names it in errors); FormatError when
    it is missing, unreadable or of another schema (with a hint when it is the other kind of run)."""
    info_path = run_dir / "run.json"
    if not info_path.is_file():
        raise FormatError(f"not a cslpose {kind} (no run.json)", path=run_dir)
    try:
        info = json.loads(info_path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as err:
        raise FormatError(f"cannot read run.json ({err})", path=info_path) from None
    got = info.get("schema") if isinstance(info, dict) else None
    if got != schema:
        hint = f" ({RUN_KINDS[got]})" if got in RUN_KINDS else ""
        raise FormatError(f"schema is {got!r}, expected {schema!r}{hint}", path=info_path)
    return info


def flat_keys(d: dict, prefix: str = "") -> dict:
    """A nested config dict as {"section.key": value}."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flat_keys(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def check_run_folder(out: Path, cfg, resume: bool, resumable: set[str]) -> None:
    """A run folder that already holds a run (OUT/config.yaml) needs ``resume`` and a config equal to
    its saved one outside the ``resumable`` keys; ConfigError otherwise."""
    saved = Path(out) / "config.yaml"
    if not saved.is_file():
        return
    if not resume:
        raise ConfigError("this folder already holds a run; pass --resume to continue it, or choose another "
                          "out folder", path=out)
    check_resume_config(load_yaml(saved), cfg, saved, resumable)


def check_resume_config(saved: dict, cfg, path: Path, resumable: set[str]) -> None:
    """ConfigError unless the config ``cfg`` equals the run's ``saved`` one outside ``resumable`` keys.
    A key the saved config lacks (added by a later cslpose) counts with its default value, the
    behaviour the run was trained with."""
    a, b = flat_keys(saved), flat_keys(to_dict(cfg))
    a = {**{k: v for k, v in flat_keys(to_dict(type(cfg)())).items() if k not in a}, **a}
    diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k) and k not in resumable)
    if diff:
        raise ConfigError(f"the config differs from the run's saved config in {', '.join(diff)}; resume with "
                          f"the saved one ({path}) or start a new run folder", path=path)


def read_budgets(out: Path) -> dict:
    """The step budgets that ``train.minutes`` fixed, per network name, from an existing run.json."""
    p = Path(out) / "run.json"
    if not p.is_file():
        return {}
    try:
        info = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return {}
    return {n["name"]: n["budget"] for n in info.get("networks", []) if "budget" in n}


class RunFolder:
    """A run folder made ready for training, on every rank.

    Checks it (a run already there needs ``resume`` and a matching config, outside ``resumable``
    keys), then rank 0 writes config.yaml (once) and run.json (``info``, with the budgets an
    earlier start fixed), with barriers so that no rank sees the folder half-made: every rank has
    checked before rank 0 writes, and rank 0 has written before any rank goes on.
    """

    def __init__(self, cfg, dist: Dist, info: dict, *, resume: bool, resumable: set[str]):
        self.out, self.dist, self.info = Path(cfg.out), dist, info
        check_run_folder(self.out, cfg, resume, resumable)
        dist.barrier()
        budgets = read_budgets(self.out) if resume else {}
        for net in info["networks"]:
            if net["name"] in budgets:
                net["budget"] = budgets[net["name"]]
        if dist.main:
            self.out.mkdir(parents=True, exist_ok=True)
            if not (self.out / "config.yaml").is_file():
                save_config(cfg, self.out / "config.yaml")
            self._write_info()
        dist.barrier()

    def _write_info(self) -> None:
        write_text_atomic(self.out / "run.json", json.dumps(self.info, indent=2))

    def _entry(self, name: str) -> dict:
        return next(n for n in self.info["networks"] if n["name"] == name)

    def budget(self, name: str) -> dict | None:
        """The step budget an earlier start of this run by minutes fixed for network ``name``."""
        return self._entry(name).get("budget")

    def record_budget(self, name: str, budget: dict) -> None:
        """Keep the budget just fixed for network ``name`` in run.json (rank 0 writes)."""
        self._entry(name)["budget"] = budget
        if self.dist.main:
            self._write_info()
