"""BOP19 scoring (VSD, MSSD, MSPD, average recall), as the BOP toolkit computes it.

Public API: :func:`load_dataset` (what scoring reads of a dataset), :func:`evaluate` (one results
file -> :class:`EvalResult` whose ``scores`` is the JSON content), :class:`EvalConfig`, and the
writers of :mod:`.report`. Submodules: ``errors`` (the error functions), ``matching`` (targets and
greedy matching), ``score`` (recalls, AR), ``vsd`` (parallel depth rendering), ``synthetic`` (a
tiny dataset with known symmetries for tests and benchmarks).
"""

from .dataset import EvalDataset, load_dataset
from .pipeline import EvalConfig, EvalResult, evaluate

__all__ = ["EvalConfig", "EvalDataset", "EvalResult", "evaluate", "load_dataset"]
