"""``train.share_objects: auto``: one network for all objects, or one per object, by measurement.

The measured cells are those of ``benchmarks/many.py`` (docs/results/many.md): a number of parts,
a total budget of ``--minutes``, and the AR RGB-D each mode reached with ``configs/cpu.yaml`` from
the trunk (GT boxes with a 5 % jitter, a fresh test split, no refinement). ``auto`` takes the
mode that scored higher in the nearest measured cell, the distance being
``|ln(parts / parts_cell)| + |ln(minutes / minutes_cell)|`` (twice the parts or half the minutes
count alike). Without ``--minutes`` (a run by steps or epochs every network trains the steps the
config gives, however many objects there are) and for one object, auto is one network per object,
as the paper; so is it with ``data.negatives`` (negatives are for per-object networks).
"""

from __future__ import annotations

import math
from typing import NamedTuple


class Cell(NamedTuple):
    """One measured cell of benchmarks/many.py: AR RGB-D of each mode."""

    parts: int
    minutes: float
    ar_per_object: float
    ar_shared: float


#: docs/results/many.json, rows with input "rgbd" (add a cell here when the benchmark measures one;
#: a test keeps the two equal). The minutes are those of the machine that measured the cell (steps
#: summed over the per-object networks): 6 parts in 30 minutes on an fp32 CPU (11,822 steps), in 60
#: and 120 on a CPU with native bf16 (48,329 and 86,088), 12 parts on CPUs with native bf16 (19,794
#: steps in 30 minutes, 42,396 in 60, 141,601 in 120 in a faster session).
MEASURED = (
    Cell(6, 30, 0.2711, 0.1911),
    Cell(6, 60, 0.4234, 0.3655),
    Cell(6, 120, 0.5052, 0.4118),
    Cell(12, 30, 0.1962, 0.1315),
    Cell(12, 60, 0.2991, 0.1971),
    Cell(12, 120, 0.4202, 0.2771),
)


def nearest_cell(parts: int, minutes: float, cells=MEASURED) -> Cell:
    """The measured cell nearest to ``parts`` objects trained for ``minutes`` in all (see above)."""
    return min(cells, key=lambda c: abs(math.log(parts / c.parts)) + abs(math.log(minutes / c.minutes)))


def resolve_share_objects(value, parts: int, minutes: float, negatives: float = 0.0, cells=MEASURED) -> bool:
    """``train.share_objects`` as a bool: ``value`` itself when it is one; for "auto" whether one
    shared network measured better than one per object (in the nearest of ``cells``) for ``parts``
    objects and ``minutes`` of training in all (0 = a run by steps), per the module docstring."""
    if value != "auto":
        return bool(value)
    if parts <= 1 or minutes <= 0 or negatives > 0:
        return False
    cell = nearest_cell(parts, minutes, cells)
    return cell.ar_shared > cell.ar_per_object
