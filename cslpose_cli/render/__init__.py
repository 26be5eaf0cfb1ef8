"""The rendering stage of ``render-gt``: renderer (pyrender, EGL/OSMesa), gtinfo (masks, visibility,
targets), synth (training scenes from models), dataset_gt (the missing ground truth of an existing
BOP split), depth_noise (sensor-like depth). The models themselves come from :mod:`cslpose_cli.models`,
the batch machinery (shards, records, the pool) from :mod:`cslpose_cli.batch`. Importing this
package imports no OpenGL."""
