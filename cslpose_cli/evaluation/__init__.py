"""BOP19 scoring (VSD, MSSD, MSPD, average recall), as the BOP toolkit computes it.

Public API: :func:`load_dataset` (what scoring reads of a dataset), :func:`evaluate` (one results
file -> :class:`EvalResult` whose ``scores`` is the JSON content; one scene at a time, each
scene's details handed to an ``on_scene`` callback), :class:`EvalConfig`, and the writers of
:mod:`.report`. Submodules: ``errors`` (the error functions), ``matching`` (targets and
greedy matching), ``score`` (recalls, AR), ``workers`` (the errors of many pairs, in worker processes), ``synthetic`` (a
tiny dataset with known symmetries for tests and benchmarks).
"""

from .dataset import EvalDataset, load_dataset
from .pipeline import EvalConfig, EvalResult, evaluate

__all__ = ["EvalConfig", "EvalDataset", "EvalResult", "evaluate", "load_dataset"]
