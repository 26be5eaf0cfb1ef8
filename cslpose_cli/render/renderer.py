"""Headless depth and shaded-grey rendering with pyrender (EGL, falling back to OSMesa).

One module serves ``render-gt`` (masks, object coordinates, synthetic images), ``eval`` (VSD depth
renders) and pictures. Conventions:

* OpenCV camera (x right, y down, z forward), pixel centres at integer coordinates, K (3, 3) px,
  lengths in mm, poses model-to-camera ``p_cam = R_m2c p_obj + t_m2c``;
* depth is z-depth in mm, float32, 0 = background (nothing rendered);
* ``pixel_convention="opencv"`` is exact (checked against ray casting to < 0.01 mm depth and
  IoU > 0.999); ``"bop"`` reproduces the BOP toolkit's renderer, whose images sit half a pixel up
  and to the left (it treats pixel (0, 0) as covering [0, 1] x [0, 1]).

Traps handled here (see the project's environment notes): the GL platform must be chosen before
pyrender or PyOpenGL are imported (so pyrender is imported lazily, the first time a
:class:`Renderer` is made); EGL on a machine without a GPU needs ``EGL_PLATFORM=surfaceless``;
pyrender's 4x multisampling is replaced by plain renderbuffers (exact depth, hard edges, faster);
pyrender's pixel-edge convention gets cx + 0.5, cy + 0.5; clip planes are fitted to the scene's
bounding spheres so the 24-bit depth buffer resolves ~1e-4 mm; numpy 2 lacks ``np.infty``.

Renderers share one GL context per process: make them in the process that renders (workers make
their own) and :meth:`Renderer.close` them, or use them as context managers. OpenGL does not
survive fork(): a forked child of a process that has a context gets a :class:`RendererError`
(start such workers with 'spawn'; :func:`gl_context_exists` tells).
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from typing import Hashable, Sequence

import numpy as np

from ..errors import CslposeError, GeometryError
from ..geometry.camera import check_K

#: Backends tried in order when ``PYOPENGL_PLATFORM`` is not set by the user.
BACKENDS = ("egl", "osmesa")
PIXEL_CONVENTIONS = ("opencv", "bop")

_PROBE = ("import pyrender, numpy as np\n"
          "r = pyrender.OffscreenRenderer(8, 8)\n"
          "s = pyrender.Scene()\n"
          "s.add(pyrender.IntrinsicsCamera(8, 8, 4, 4))\n"
          "r.render(s, flags=pyrender.RenderFlags.DEPTH_ONLY)\n"
          "r.delete()\n")


class RendererError(CslposeError):
    """No headless OpenGL backend works (missing Debian packages, broken drivers)."""


def _backend_env(backend: str) -> dict[str, str]:
    env = {"PYOPENGL_PLATFORM": backend}
    if backend == "egl" and "EGL_PLATFORM" not in os.environ and not os.path.exists("/dev/nvidia0"):
        env["EGL_PLATFORM"] = "surfaceless"  # Mesa llvmpipe / render nodes without a display
    return env


def select_backend() -> str:
    """Choose and set the GL platform for this process (and the workers it starts); returns it.

    Respects a ``PYOPENGL_PLATFORM`` set by the user. Otherwise each backend of :data:`BACKENDS`
    is probed once in a subprocess (PyOpenGL fixes its platform at import, so a failed try cannot
    be undone in-process); the winner is written to ``os.environ``. Raises :class:`RendererError`.
    """
    if os.environ.get("PYOPENGL_PLATFORM"):
        return os.environ["PYOPENGL_PLATFORM"]
    if "OpenGL" in sys.modules:
        raise RendererError("PyOpenGL was imported before the renderer chose its backend; set "
                            "PYOPENGL_PLATFORM=egl (or osmesa) in the environment")
    errors = []
    for backend in BACKENDS:
        env = {**os.environ, **_backend_env(backend)}
        proc = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=120)
        if proc.returncode == 0:
            os.environ.update(_backend_env(backend))
            return backend
        tail = (proc.stderr.strip().splitlines() or ["?"])[-1]
        errors.append(f"{backend}: {tail}")
    raise RendererError("no headless OpenGL backend works (" + "; ".join(errors) + "); install the Debian "
                        "packages libegl1 libegl-mesa0 libgl1-mesa-dri (EGL) or libosmesa6 (OSMesa)")


# Our own shaders for shaded renders: the fragment writes the camera-frame surface normal and the
# grey albedo; the lighting is then computed in numpy (pyrender's PBR shader costs ~150 ms per
# 720 x 540 frame on llvmpipe, this ~10 ms). pyrender looks them up as mesh.vert / mesh.frag.
_NORMAL_VERT = """#version 330 core
layout(location = 0) in vec3 position;
layout(location = NORMAL_LOC) in vec3 normal;
layout(location = INST_M_LOC) in mat4 inst_m;
uniform mat4 P;
uniform mat4 V;
uniform mat4 M;
out vec3 frag_normal;
void main()
{
    mat4 MV = V * M * inst_m;
    gl_Position = P * MV * vec4(position, 1.0);
    frag_normal = mat3(MV) * normal;  // rigid poses: no inverse-transpose needed
}
"""
_NORMAL_FRAG = """#version 330 core
struct Material { vec4 base_color_factor; };
uniform Material material;
in vec3 frag_normal;
out vec4 frag_color;
void main()
{
    vec3 n = normalize(frag_normal);
    if (!gl_FrontFacing) n = -n;
    frag_color = vec4(0.5 * n + 0.5, material.base_color_factor.r);
}
"""
_SHADER_DIR: list[str] = []


def _normal_shader_dir() -> str:
    """The folder of the normal shader's files (pyrender reads shaders from files): one per user and
    shader text, written once and shared by every process (render workers included), so nothing is
    left behind per process."""
    if not _SHADER_DIR:
        import hashlib
        import shutil
        import tempfile

        key = hashlib.sha1((_NORMAL_VERT + _NORMAL_FRAG).encode()).hexdigest()[:12]
        d = os.path.join(tempfile.gettempdir(), f"cslpose-shaders-{getattr(os, 'getuid', lambda: 0)()}-{key}")
        if not os.path.isfile(os.path.join(d, "mesh.frag")):
            tmp = tempfile.mkdtemp(prefix="cslpose-shaders-tmp-")
            for name, text in (("mesh.vert", _NORMAL_VERT), ("mesh.frag", _NORMAL_FRAG)):
                with open(os.path.join(tmp, name), "w") as f:
                    f.write(text)
            try:
                os.rename(tmp, d)  # atomic: a process that finds d finds both files
            except OSError:  # another process was first, or d is a broken leftover: then keep our own
                if os.path.isfile(os.path.join(d, "mesh.frag")):
                    shutil.rmtree(tmp, ignore_errors=True)
                else:
                    d = tmp
        _SHADER_DIR.append(d)
    return _SHADER_DIR[0]


def shade_normals(normal_rgba: np.ndarray, light: "Light") -> np.ndarray:
    """Grey Lambert + Blinn-Phong shading of a normal/albedo render.

    normal_rgba: (H, W, 4) uint8 from the normal shader (rgb = 0.5 n_gl + 0.5, a = albedo; 0 =
    background) -> (H, W) uint8 grey, 0 where nothing was rendered.
    """
    rgba = np.asarray(normal_rgba)
    fg = rgba[..., 3] > 0
    px = rgba[fg].astype(np.float32) * np.float32(2.0 / 255.0) - 1.0  # (M, 4), only covered pixels
    n = px[:, :3] * np.array([1.0, -1.0, -1.0], np.float32)  # GL camera frame -> OpenCV camera frame
    n /= np.maximum(np.sqrt(np.einsum("ij,ij->i", n, n)), 1e-6)[:, None]
    d = np.asarray(light.direction, np.float32)
    d = d / np.linalg.norm(d)
    h = -d + np.array([0.0, 0.0, -1.0], np.float32)  # half vector: towards light + towards camera
    h /= np.linalg.norm(h)
    lam = np.clip(-(n @ d), 0.0, None)
    spec = np.clip(n @ h, 0.0, None) ** np.float32(light.shininess)
    albedo = (px[:, 3] + 1.0) * 0.5
    g = albedo * (light.ambient + (1.0 - light.ambient) * light.intensity * lam) + light.specular * spec
    out = np.zeros(fg.shape, np.uint8)
    out[fg] = np.clip(np.round(g * 255.0), 0, 255).astype(np.uint8)
    return out


_PATCHED = False


def _import_pyrender():
    """Import pyrender after choosing the backend, and patch it once (MSAA off, np.infty)."""
    global _PATCHED
    select_backend()
    if not hasattr(np, "infty"):
        np.infty = np.inf  # numpy 2 removed it; pyrender's bounds code still uses it
    import pyrender
    import pyrender.renderer as prr
    import pyrender.shader_program  # noqa: F401  (ShaderProgramCache for our normal shader)

    if not _PATCHED:
        plain = prr.glRenderbufferStorage

        def _single_sample(target, _samples, internalformat, width, height):
            plain(target, internalformat, width, height)

        # pyrender allocates its main framebuffer with 4x MSAA; with single-sample storage the
        # final blit is an exact copy: depth from the pixel centre, hard silhouette edges.
        prr.glRenderbufferStorageMultisample = _single_sample
        if os.environ.get("PYOPENGL_PLATFORM") == "osmesa":
            # Mesa's OSMesa contexts do support framebuffer objects; pyrender assumes not and would
            # destroy and re-create the whole context (and our uploaded meshes and shaders) at every
            # change of the viewport size, e.g. for each instance window.
            from pyrender.platforms.osmesa import OSMesaPlatform

            OSMesaPlatform.supports_framebuffers = lambda self: True
        _PATCHED = True
    return pyrender


@dataclass
class Instance:
    """One object placed in a scene: a model key (added with :meth:`Renderer.add_model`) and its
    model-to-camera pose R_m2c (3, 3), t_m2c (3,) mm."""

    key: Hashable
    R_m2c: np.ndarray
    t_m2c: np.ndarray


@dataclass
class Light:
    """Lighting of shaded renders: a directional light along ``direction`` (camera frame, pointing
    from the light towards the scene), diffuse ``intensity``, ``ambient`` fraction in 0..1 and a
    specular highlight (``specular`` strength, ``shininess`` exponent) like T-LESS's plastic parts."""

    direction: np.ndarray
    intensity: float = 1.0
    ambient: float = 0.3
    specular: float = 0.15
    shininess: float = 20.0


@dataclass
class InstanceRender:
    """One instance rendered alone: ``window`` [x, y, w, h] in image pixels (may extend outside the
    image when rendered amodally) and ``depth`` (h, w) float32 mm of that window (0 = not covered).
    Pixel (i, j) of ``depth`` is image pixel (x + j, y + i)."""

    window: tuple[int, int, int, int]
    depth: np.ndarray

    def in_image(self, width: int, height: int) -> np.ndarray:
        """The instance's depth pasted into a full (height, width) image (float32 mm, 0 elsewhere)."""
        out = np.zeros((height, width), np.float32)
        x, y, w, h = self.window
        x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + w, width), min(y + h, height)
        if x1 > x0 and y1 > y0:
            out[y0:y1, x0:x1] = self.depth[y0 - y:y1 - y, x0 - x:x1 - x]
        return out


@dataclass
class SceneRender:
    """A rendered scene, (H, W) images of the call's camera.

    depth: float32 mm z-depth of the nearest surface, instances and clutter (0 = background);
    index: int32 index into the call's ``instances`` of the instance owning each pixel, -1 for
    background or where clutter is in front; instances: one :class:`InstanceRender` per instance
    (each rendered alone: full silhouettes, for masks and visibility); gray: (H, W) uint8 shaded
    image (None unless ``shade``).
    """

    depth: np.ndarray
    index: np.ndarray
    instances: list[InstanceRender]
    gray: np.ndarray | None


def _check_pose(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if R.shape != (3, 3) or t.shape != (3,):
        raise GeometryError(f"pose must be R (3, 3) and t (3,), got {R.shape} and {t.shape}")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise GeometryError("pose has NaN or infinite values")
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
        raise GeometryError("R_m2c is not a rotation (orthonormal, det +1)")
    return R, t


def _camera_class(pyrender):
    class _OpenCVCamera(pyrender.IntrinsicsCamera):
        """IntrinsicsCamera with skew (K[0, 1]); cx, cy in pyrender's pixel-edge convention."""

        def __init__(self, fx, fy, cx, cy, skew, znear, zfar):
            super().__init__(fx, fy, cx, cy, znear=znear, zfar=zfar)
            self.skew = skew

        def get_projection_matrix(self, width=None, height=None):
            P = super().get_projection_matrix(width, height)
            P[0, 1] = -2.0 * self.skew / width  # y_gl = -y_cv
            return P

    return _OpenCVCamera


_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV camera = pyrender camera at this pose
_BEHIND = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, -1e6], [0, 0, 0, 1.0]])  # clipped away

# One GL context per process, shared by every Renderer (pyrender's EGL teardown terminates the
# display for everyone, so contexts cannot be made and deleted independently).
_CONTEXT: dict = {"renderer": None, "users": 0, "pid": None}


def _acquire_context(pr, width: int, height: int):
    if _CONTEXT["renderer"] is not None and _CONTEXT["pid"] != os.getpid():
        # Mesa's state does not survive fork(): a new context in the child deadlocks (measured).
        raise RendererError("this process was forked from one that had a GL context, and OpenGL cannot be used "
                            "after fork(); start worker processes with multiprocessing's 'spawn' method, or make "
                            "renderers only in the workers")
    if _CONTEXT["renderer"] is None:
        try:
            _CONTEXT["renderer"] = pr.OffscreenRenderer(width, height)
        except Exception as err:  # EGL/OSMesa context errors come in many types
            raise RendererError(f"cannot create an offscreen GL context ({type(err).__name__}: {err})") from None
        _CONTEXT["pid"] = os.getpid()
    _CONTEXT["users"] += 1
    return _CONTEXT["renderer"]


def gl_context_exists() -> bool:
    """True once this process has a GL context (then fork()-ed children must not render: use spawn)."""
    return _CONTEXT["renderer"] is not None


def _release_shaders(cache) -> None:
    if _CONTEXT["renderer"] is not None and _CONTEXT["pid"] == os.getpid():
        _CONTEXT["renderer"]._platform.make_current()
        cache.clear()


def _release_context() -> None:
    if _CONTEXT["pid"] != os.getpid():
        return  # a Renderer inherited through fork() (not usable here)
    _CONTEXT["users"] -= 1
    if _CONTEXT["users"] <= 0 and _CONTEXT["renderer"] is not None:
        _CONTEXT["renderer"].delete()
        _CONTEXT["renderer"], _CONTEXT["users"] = None, 0


class Renderer:
    """Offscreen renderer of meshes in mm for an image of ``width`` x ``height`` pixels.

    >>> r = Renderer(640, 480); r.add_model(1, mesh)             # doctest: +SKIP
    >>> depth = r.render_depth(1, K, R_m2c, t_m2c)               # (480, 640) float32 mm
    >>> out = r.render_scene(K, [Instance(1, R, t)], shade=True)  # depth, index, inst_depth, gray
    >>> r.close()

    ``pixel_convention``: "opencv" (exact) or "bop" (the BOP toolkit's half-pixel offset).
    """

    def __init__(self, width: int, height: int, *, pixel_convention: str = "opencv"):
        if int(width) <= 0 or int(height) <= 0:
            raise GeometryError(f"image size must be positive, got {width} x {height}")
        if pixel_convention not in PIXEL_CONVENTIONS:
            raise GeometryError(f"pixel convention must be one of {PIXEL_CONVENTIONS}, got {pixel_convention!r}")
        self.width, self.height = int(width), int(height)
        self.pixel_convention = pixel_convention
        self._pr = _import_pyrender()
        self._Camera = _camera_class(self._pr)
        self._renderer = _acquire_context(self._pr, self.width, self.height)
        self._scene = self._pr.Scene(bg_color=np.zeros(4), ambient_light=np.zeros(3))
        self._cam_node = self._scene.add(self._Camera(1, 1, 0, 0, 0, 1.0, 2.0), pose=_CV_TO_GL)
        self._meshes: dict[Hashable, object] = {}
        self._anchors: dict[Hashable, object] = {}
        self._spheres: dict[Hashable, tuple[np.ndarray, float]] = {}  # bounding sphere (centre, radius)
        self._boxes: dict[Hashable, tuple[np.ndarray, np.ndarray]] = {}  # model-frame AABB (lo, hi)
        self._normal_cache = None
        self.backend = os.environ.get("PYOPENGL_PLATFORM", "?")

    # ------------------------------------------------------------------ models

    def add_model(self, key: Hashable, mesh, *, color: float = 0.7) -> None:
        """Register a trimesh mesh (vertices in mm, model frame) under ``key`` (an obj_id).

        ``color``: grey albedo in 0..1 used by shaded renders. Replaces an earlier model of the key.
        """
        v = np.asarray(mesh.vertices, dtype=np.float64)
        if len(v) == 0 or len(mesh.faces) == 0:
            raise GeometryError(f"model {key!r} has no triangles")
        mat = self._pr.MetallicRoughnessMaterial(baseColorFactor=[color, color, color, 1.0], metallicFactor=0.0,
                                                 roughnessFactor=0.6, doubleSided=True)
        if key in self._anchors:
            self._scene.remove_node(self._anchors.pop(key))
        pm = self._pr.Mesh.from_trimesh(mesh, material=mat, smooth=False)
        pm.is_visible = False
        self._meshes[key] = pm
        # A permanent node behind the camera keeps the mesh in the scene, so pyrender uploads it to
        # the GPU once instead of at every render (it frees meshes that leave the scene).
        self._anchors[key] = self._scene.add(pm, pose=_BEHIND)
        lo, hi = v.min(axis=0), v.max(axis=0)
        c = (lo + hi) / 2
        self._spheres[key] = (c, float(np.linalg.norm(v - c, axis=1).max()))
        self._boxes[key] = (lo, hi)

    def set_albedo(self, key: Hashable, albedo: float) -> None:
        """Change the grey albedo (0..1) of a model for later shaded renders."""
        a = float(np.clip(albedo, 0.0, 1.0))
        for prim in self._meshes[key].primitives:
            prim.material.baseColorFactor = np.array([a, a, a, 1.0])

    def has_model(self, key: Hashable) -> bool:
        return key in self._meshes

    # ------------------------------------------------------------------ rendering

    def _camera(self, K: np.ndarray, offset: tuple[int, int], instances: Sequence[Instance]):
        K = check_K(K)
        shift = 0.5 if self.pixel_convention == "opencv" else 0.0
        # Clip planes fitted to the instances' bounding spheres (z-range), for depth resolution.
        zs = []
        for inst in instances:
            c, r = self._spheres[inst.key]
            z = float((inst.R_m2c @ c + inst.t_m2c)[2])
            zs.append((z - r, z + r))
        near = max(1.0, 0.98 * min(a for a, _ in zs)) if zs else 10.0
        far = max(near + 1.0, 1.02 * max(b for _, b in zs) + 1.0) if zs else 5000.0
        return self._Camera(K[0, 0], K[1, 1], K[0, 2] + shift - offset[0], K[1, 2] + shift - offset[1],
                            K[0, 1], near, far)

    def _render(self, K, instances: Sequence[Instance], *, size=None, offset=(0, 0), light: Light | None = None,
                shade: bool = False):
        pr = self._pr
        for inst in instances:
            if inst.key not in self._meshes:
                raise GeometryError(f"no model {inst.key!r} was added to the renderer")
        w, h = size if size is not None else (self.width, self.height)
        self._renderer.viewport_width, self._renderer.viewport_height = int(w), int(h)
        self._cam_node.camera = self._camera(K, offset, instances)
        wanted = {inst.key for inst in instances}
        for key, m in self._meshes.items():
            m.is_visible = key in wanted
        nodes = []
        for inst in instances:
            pose = np.eye(4)
            pose[:3, :3], pose[:3, 3] = inst.R_m2c, inst.t_m2c
            nodes.append(self._scene.add(self._meshes[inst.key], pose=pose))
        try:
            if shade:
                light = light or Light(np.array([0.3, 0.5, 1.0]))
                inner = self._renderer._renderer  # pyrender.Renderer: swap in the normal shader
                default_cache = inner._program_cache
                if self._normal_cache is None:
                    self._normal_cache = pr.shader_program.ShaderProgramCache(shader_dir=_normal_shader_dir())
                inner._program_cache = self._normal_cache
                try:
                    color, depth = self._renderer.render(self._scene, flags=pr.RenderFlags.RGBA)
                finally:
                    inner._program_cache = default_cache
                return np.asarray(depth, dtype=np.float32), shade_normals(np.asarray(color), light)
            depth = self._renderer.render(self._scene, flags=pr.RenderFlags.DEPTH_ONLY)
            return np.asarray(depth, dtype=np.float32), None
        finally:
            for n in nodes:
                self._scene.remove_node(n)

    def render_depth(self, key: Hashable, K: np.ndarray, R_m2c: np.ndarray, t_m2c: np.ndarray, *,
                     window: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """Depth of one model at a pose: (H, W) float32 z-depth in mm, 0 = background.

        ``window`` [x, y, w, h] (image pixels, may lie partly or wholly outside the image) renders
        that window of the same camera instead, as an (h, w) image: pixel (i, j) is image pixel
        (x + j, y + i). Used for the full silhouette of objects that leave the image.
        """
        R, t = _check_pose(R_m2c, t_m2c)
        inst = [Instance(key, R, t)]
        if window is None:
            return self._render(K, inst)[0]
        x, y, w, h = (int(v) for v in window)
        if w <= 0 or h <= 0:
            raise GeometryError(f"window must have positive size, got {window}")
        return self._render(K, inst, size=(w, h), offset=(x, y))[0]

    def projected_box(self, key: Hashable, K: np.ndarray, R_m2c: np.ndarray, t_m2c: np.ndarray
                      ) -> tuple[int, int, int, int] | None:
        """A window [x, y, w, h] (image pixels) that surely contains the model's silhouette, from its
        bounding box's projected corners (one pixel of margin); None if the box reaches behind the
        camera's near plane (then no finite window is known)."""
        lo, hi = self._boxes[key]
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        cam = corners @ np.asarray(R_m2c, float).T + np.asarray(t_m2c, float)
        if cam[:, 2].min() <= 1.0:
            return None
        K = check_K(K)
        uv = cam @ K.T
        uv = uv[:, :2] / uv[:, 2:]
        x0, y0 = np.floor(uv.min(axis=0)).astype(int) - 1
        x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 2
        return int(x0), int(y0), int(x1 - x0), int(y1 - y0)

    def render_instance(self, key: Hashable, K: np.ndarray, R_m2c: np.ndarray, t_m2c: np.ndarray, *,
                        region: tuple[int, int, int, int] | None = None) -> InstanceRender:
        """One model alone, rendered only in the window where it can appear (fast for small objects).

        ``region`` [x, y, w, h] (image pixels) bounds the window; default: the image. The BOP
        toolkit's amodal region is ``(-W, -H, 3 W, 3 H)``. The window is empty (w = h = 0) when the
        object projects outside the region.
        """
        R, t = _check_pose(R_m2c, t_m2c)
        rx, ry, rw, rh = region if region is not None else (0, 0, self.width, self.height)
        box = self.projected_box(key, K, R, t)
        bx, by, bw, bh = box if box is not None else (rx, ry, rw, rh)
        x0, y0 = max(bx, rx), max(by, ry)
        x1, y1 = min(bx + bw, rx + rw), min(by + bh, ry + rh)
        if x1 <= x0 or y1 <= y0:
            return InstanceRender((int(x0), int(y0), 0, 0), np.zeros((0, 0), np.float32))
        window = (int(x0), int(y0), int(x1 - x0), int(y1 - y0))
        return InstanceRender(window, self.render_depth(key, K, R, t, window=window))

    def render_scene(self, K: np.ndarray, instances: Sequence[Instance], *, clutter: Sequence[Instance] = (),
                     shade: bool = False, light: Light | None = None,
                     region: tuple[int, int, int, int] | None = None) -> SceneRender:
        """Render several instances together (plus optional ``clutter`` that only occludes).

        Returns a :class:`SceneRender`. Each instance is also rendered alone (its full silhouette,
        needed for masks and visibility) in its window, bounded by ``region`` (see
        :meth:`render_instance`; pass the amodal region to get silhouettes beyond the image). The
        scene depth is the per-pixel minimum over instances (and clutter, rendered in one more pass
        with the instances), ``index`` names the instance that owns the pixel. With ``shade`` that
        pass is a lit grey image.
        """
        instances = [Instance(i.key, *_check_pose(i.R_m2c, i.t_m2c)) for i in instances]
        clutter = [Instance(i.key, *_check_pose(i.R_m2c, i.t_m2c)) for i in clutter]
        H, W = self.height, self.width
        renders = [self.render_instance(i.key, K, i.R_m2c, i.t_m2c, region=region) for i in instances]
        nearest = np.full((H, W), np.inf, np.float32)
        index = np.full((H, W), -1, np.int32)
        for k, ir in enumerate(renders):
            x, y, w, h = ir.window
            x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + w, W), min(y + h, H)
            if x1 <= x0 or y1 <= y0:
                continue
            d = ir.depth[y0 - y:y1 - y, x0 - x:x1 - x]
            nw, iw = nearest[y0:y1, x0:x1], index[y0:y1, x0:x1]  # views
            closer = (d > 0) & (d < nw)
            nw[closer] = d[closer]
            iw[closer] = k
        gray = None
        if shade or clutter:
            depth, gray = self._render(K, [*instances, *clutter], shade=shade, light=light)
        else:
            depth = np.where(np.isfinite(nearest), nearest, 0).astype(np.float32)
        # A pixel belongs to an instance when the instance is the nearest surface of the scene.
        owned = np.isfinite(nearest) & (np.abs(nearest - depth) <= 1e-3 * np.maximum(depth, 1.0))
        index = np.where(owned, index, -1).astype(np.int32)
        return SceneRender(depth=depth, index=index, instances=renders, gray=gray)

    # ------------------------------------------------------------------ lifetime

    def close(self) -> None:
        """Free the GL context (the renderer cannot be used afterwards)."""
        if getattr(self, "_renderer", None) is not None:
            self._renderer = None
            self._meshes, self._anchors, self._scene = {}, {}, None
            if self._normal_cache is not None:
                _release_shaders(self._normal_cache)
                self._normal_cache = None
            _release_context()

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):  # pragma: no cover - best effort at interpreter exit
        try:
            self.close()
        except Exception:
            pass


__all__ = ["Renderer", "Instance", "InstanceRender", "Light", "SceneRender", "RendererError", "select_backend",
           "gl_context_exists", "PIXEL_CONVENTIONS"]
