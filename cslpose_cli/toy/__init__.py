"""The paper's 1-DoF toy study (Table I, Fig. 2): a 6-fold textured disc seen by a line camera.

Modules: ``data`` (disc, texture, camera, images, object-point tables), ``models`` (1-D CNNs),
``losses`` (Eqs. 3-9), ``study`` (training runs, median selection, metrics, resumable JSON),
``plots`` (Fig. 2-like PNGs).
"""
