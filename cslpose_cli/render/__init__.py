"""Rendering stage (floor 3): renderer (pyrender, EGL/OSMesa), gtinfo (masks, visibility, targets),
synth (training scenes), builtin (procedural objects). Importing this package imports no OpenGL."""
