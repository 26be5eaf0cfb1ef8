"""cslpose: 6-DoF pose estimation of symmetric objects with the closed symmetry loop (csl).

Richter-Klug and Frese, "Handling Object Symmetries in CNN-based Pose Estimation", ICRA 2021.
"""

__version__ = "0.1.0"
