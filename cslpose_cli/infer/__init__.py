"""``cslpose infer``: detections -> 6-DoF poses (docs/infer.md).

Pipeline per detection (frames and units as in ``geometry``; pixels of the ORIGINAL image):

1. a square crop of side max(w, h) of the detection box, centred on it, resampled to the network
   input (``nn.data`` crop convention: the outputs lie on the same square at half resolution);
2. the network, batched over the detections of an image; segmentation > ``seg_threshold``;
3. csl: destar (star + dash -> object points consistent up to one symmetry); baselines: the
   predicted object coordinates as they are;
4. OpenCV RANSAC PnP for the initial pose and the outliers (with ``hypotheses`` > 1 the best
   distinct poses, and with depth 3D-3D poses too), then Levenberg-Marquardt on SE(3) minimising
   sum d^T Omega d (Omega from the network's pixel-uncertainty head), plus depth residuals weighted
   by the depth-uncertainty head when a depth image is given (the paper's depth fusion); the 6 x 6
   covariance is the inverse of the final Hessian;
5. with depth, the pose is first placed along its ray by the depth, and refined by ICP after the
   LM (``geometry.refine``); several hypotheses are rendered and verified against the
   segmentation (and the depth), the best kept.

Too few points or a failed solve skips the detection with a recorded reason; one bad detection
never stops a split.

The modules, in the order of a run:

- :mod:`.jobs`: the images to infer (a split's, or one image), their cameras and detections, and
  the checks of a detection;
- :mod:`.predictor`: the trained networks (a run folder or ONNX files) and the crop of a detection;
- :mod:`.decode`: one instance's maps -> pose (destar, PnP hypotheses, depth placement, LM fusion,
  ICP, verification; shared with ``--from-maps``), and the refinement plan;
- :mod:`.pipeline`: one image (crops, network, decode) and ``--from-maps``;
- :mod:`.results`: estimates and skips, the output files' names, the BOP CSV and poses.json;
- :mod:`.progress`: a split's progress file, so that a killed run continues where it stopped;
- :mod:`.run`: one whole ``cslpose infer`` run, from its parsed flags to its output files.
"""
