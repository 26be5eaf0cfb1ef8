"""The paper's geometry: symmetry model, csl star/dash/destar, camera helpers, PnP. Pure numpy."""

from .camera import backproject, pixel_grid, pixel_rays, project, ray_rotations
from .csl import DestarResult, dash, destar, star, star_candidates, undash
from .pnp import PnPResult, RefinedPose, refine_pose, solve_pnp_ransac
from .symmetry import (NO_SYMMETRY, SymmetrySpec, eval_symmetry_transforms, spec_to_bop, symmetries_from_models_info,
                       symmetry_from_info)

__all__ = [
    "DestarResult", "NO_SYMMETRY", "PnPResult", "RefinedPose", "refine_pose", "SymmetrySpec", "backproject", "dash", "destar",
    "eval_symmetry_transforms", "pixel_grid", "pixel_rays", "project", "ray_rotations", "solve_pnp_ransac",
    "spec_to_bop", "star", "star_candidates", "symmetries_from_models_info", "symmetry_from_info", "undash",
]
