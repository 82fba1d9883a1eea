"""Offscreen RGB + metric z-depth rendering with pyrender.

`Renderer` wraps one ``pyrender.OffscreenRenderer`` (one GL context, reused across views and scenes)
and renders a `SceneSpec` — textured triangle meshes and lights in world coordinates — from an
OpenCV camera-to-world pose and our intrinsics. It returns RGB in [0, 1] and z-depth in scene units
with exactly 0 where no surface is seen.

pyrender is imported here, lazily, and nowhere outside ``nvs_jax.data``. EGL is the default platform
(``PYOPENGL_PLATFORM`` is set when unset): on a machine without a GPU, Mesa's llvmpipe renders through
it in software.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from nvs_jax import camera

__all__ = ["MeshItem", "Light", "SceneSpec", "Renderer", "ImageTooLarge", "textured_mesh"]


@dataclasses.dataclass
class MeshItem:
    """One textured mesh with per-corner attributes (non-indexed triangles).

    positions, normals: [3T, 3] float32; uv: [3T, 2] float32; texture: [S, S, 3] uint8;
    tint: RGB multiplier of the texture.
    """

    positions: np.ndarray
    normals: np.ndarray
    uv: np.ndarray
    texture: np.ndarray
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclasses.dataclass
class Light:
    """``kind`` is "directional" (shining along ``direction``) or "point" (at ``position``)."""

    kind: str
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    intensity: float = 1.0
    direction: tuple[float, float, float] = (0.0, 0.0, -1.0)
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclasses.dataclass
class SceneSpec:
    meshes: list[MeshItem]
    lights: list[Light]
    ambient: float = 0.3


def textured_mesh(mesh, texture: np.ndarray, *, texture_scale: float = 1.0, tint=(1.0, 1.0, 1.0),
                  smooth: bool = True) -> MeshItem:
    """A `MeshItem` from a trimesh mesh with triplanar UVs: each triangle takes the two world coordinates
    across its dominant normal axis, times ``texture_scale`` (texture repeats per scene unit).

    ``smooth`` keeps trimesh's vertex normals (round shapes shade smoothly); otherwise face normals.
    """
    faces = np.asarray(mesh.faces)
    positions = np.asarray(mesh.vertices, np.float64)[faces]  # [T, 3, 3]
    face_n = np.asarray(mesh.face_normals, np.float64)
    normals = np.asarray(mesh.vertex_normals, np.float64)[faces] if smooth else np.repeat(face_n[:, None], 3, 1)
    axis = np.argmax(np.abs(face_n), axis=1)
    keep = np.array([[1, 2], [0, 2], [0, 1]])[axis]  # [T, 2] the two axes spanning the dominant plane
    uv = np.take_along_axis(positions, np.repeat(keep[:, None, :], 3, 1), axis=2) * texture_scale
    return MeshItem(positions=positions.reshape(-1, 3).astype(np.float32),
                    normals=normals.reshape(-1, 3).astype(np.float32),
                    uv=uv.reshape(-1, 2).astype(np.float32),
                    texture=np.ascontiguousarray(texture, dtype=np.uint8),
                    tint=tuple(float(t) for t in tint))


def _import_pyrender():
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    if not hasattr(np, "infty"):  # pyrender 0.1.45 still uses the alias NumPy 2 removed
        np.infty = np.inf
    try:
        import pyrender
        import pyrender.renderer as _pr_renderer
    except Exception as e:  # missing EGL / Mesa libraries surface as ImportError or OSError
        raise RuntimeError(
            "pyrender could not start offscreen rendering "
            f"({type(e).__name__}: {e}). On Debian install libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri "
            "(bash setup.sh does), or set PYOPENGL_PLATFORM=osmesa with libosmesa6.") from e
    # pyrender always renders into a 4x multisampled framebuffer and resolves depth by taking one
    # sample, which sits up to 0.4 px away from the pixel centre: depth would not be the depth at the
    # centre. Single-sample buffers (0 samples) make depth exact; `Renderer` antialiases colour itself
    # by supersampling instead.
    gl_storage = _pr_renderer.glRenderbufferStorageMultisample
    if not getattr(gl_storage, "_single_sample", False):
        def single_sample(target, samples, internal_format, width, height):
            return gl_storage(target, 0, internal_format, width, height)

        single_sample._single_sample = True
        _pr_renderer.glRenderbufferStorageMultisample = single_sample
    return pyrender


_ORDERED_SCENE = None


def _ordered_scene_class(pr):
    """A ``pyrender.Scene`` whose mesh and light nodes come out in the order `Renderer` added them.

    pyrender keeps them in sets, ordered by memory address, so the order changes from run to run. For
    meshes it is the draw order among meshes at the same distance (ours all sit at the origin), which
    decides the pixel wherever two surfaces coincide (a seam, z-fighting); for lights it is the order
    their terms are summed in. Either way the same arguments could give different files.
    """
    global _ORDERED_SCENE
    if _ORDERED_SCENE is None:
        def added(n):
            return getattr(n, "_nvs_jax_order", 0)

        class OrderedScene(pr.Scene):
            @property
            def mesh_nodes(self):
                return sorted(self._mesh_nodes, key=added)

            @property
            def point_light_nodes(self):
                return sorted(self._point_light_nodes, key=added)

            @property
            def spot_light_nodes(self):
                return sorted(self._spot_light_nodes, key=added)

            @property
            def directional_light_nodes(self):
                return sorted(self._directional_light_nodes, key=added)

            @property
            def light_nodes(self):
                return sorted(self._point_light_nodes | self._spot_light_nodes | self._directional_light_nodes,
                              key=added)

        _ORDERED_SCENE = OrderedScene
    return _ORDERED_SCENE


class ImageTooLarge(ValueError):
    """The image, supersampled, is larger than the GL driver's largest renderbuffer or viewport."""


def _gl_max_render_side(offscreen) -> int | None:
    """The largest framebuffer side the driver behind ``offscreen`` renders, or None when unknown.

    Read while the context is current, before pyrender allocates its framebuffer on the first render:
    an oversized one fails there with an opaque GL error rather than a message naming the image size.
    """
    try:
        from OpenGL import GL

        offscreen._platform.make_current()
        renderbuffer = int(GL.glGetIntegerv(GL.GL_MAX_RENDERBUFFER_SIZE))
        viewport = int(np.min(GL.glGetIntegerv(GL.GL_MAX_VIEWPORT_DIMS)))
        return min(renderbuffer, viewport)
    except Exception:  # another platform or PyOpenGL version: leave the check to the driver
        return None


class Renderer:
    """One offscreen GL context of a fixed size; call `render` for every view, `close` at the end.

    Colour is antialiased by rendering ``supersample`` x ``supersample`` samples per pixel (odd, so the
    middle sample lies exactly on the pixel centre) and averaging them; depth is the middle sample's,
    i.e. the exact z-depth of the surface seen through the pixel centre.
    """

    def __init__(self, image_size, *, supersample: int = 3):
        self.height, self.width = (int(s) for s in image_size)
        if supersample < 1 or supersample % 2 == 0:
            raise ValueError(f"supersample must be a positive odd number, got {supersample}")
        self.supersample = int(supersample)
        pr = _import_pyrender()
        self._pr = pr
        self._r = pr.OffscreenRenderer(self.width * self.supersample, self.height * self.supersample)
        limit = _gl_max_render_side(self._r)
        side = max(self.width, self.height) * self.supersample
        if limit is not None and side > limit:
            self.close()
            raise ImageTooLarge(f"image size {self.height}x{self.width} renders into {side}-pixel buffers "
                                f"({self.supersample}x{self.supersample} supersampling); this GL driver allows at most {limit} "
                                f"(an image side of at most {limit // self.supersample})")
        self._scene_key = None
        self._scene = None
        self._cam_node = None

    def _build(self, spec: SceneSpec):
        pr = self._pr
        scene = _ordered_scene_class(pr)(ambient_light=np.full(3, spec.ambient), bg_color=np.zeros(4))
        order = iter(range(1, 1 << 30))  # see `_ordered_scene_class`
        for m in spec.meshes:
            mat = pr.MetallicRoughnessMaterial(
                baseColorTexture=pr.Texture(source=m.texture, source_channels="RGB"),
                baseColorFactor=np.array([*m.tint, 1.0]), metallicFactor=0.0, roughnessFactor=1.0,
                doubleSided=True)
            prim = pr.Primitive(positions=m.positions, normals=m.normals, texcoord_0=m.uv, material=mat)
            scene.add(pr.Mesh([prim]))._nvs_jax_order = next(order)
        for light in spec.lights:
            if light.kind == "directional":
                d = np.asarray(light.direction, np.float64)
                d /= np.linalg.norm(d)
                # pyrender's directional light shines along its node's -z axis
                up = (0.0, 0.0, 1.0) if abs(d[2]) < 0.9 else (1.0, 0.0, 0.0)
                pose = camera.opencv_to_opengl(camera.look_at(np.zeros(3), d, up))
                node = scene.add(pr.DirectionalLight(color=light.color, intensity=light.intensity), pose=pose)
            elif light.kind == "point":
                pose = np.eye(4)
                pose[:3, 3] = light.position
                node = scene.add(pr.PointLight(color=light.color, intensity=light.intensity), pose=pose)
            else:
                raise ValueError(f"unknown light kind {light.kind!r}")
            node._nvs_jax_order = next(order)
        return scene

    def render(self, spec: SceneSpec, c2w, intrinsics, *, znear: float = 0.05, zfar: float = 100.0):
        """Render ``spec`` from OpenCV ``c2w`` [4, 4] with ``intrinsics`` [3, 3] (ours).

        Returns (rgb [H, W, 3] float32 in [0, 1], depth [H, W] float32 z-depth, 0 = background).
        Surfaces outside [znear, zfar] are clipped and read as background.
        """
        camera.check_pose(c2w, "c2w")
        camera.check_intrinsics(intrinsics)
        pr = self._pr
        if self._scene_key is not spec:
            self._scene = self._build(spec)
            self._scene_key = spec
            self._cam_node = None
        s = self.supersample
        k = camera.scale_intrinsics(intrinsics, s).astype(np.float64)  # sample (s i + s//2) is pixel i's centre
        # pyrender puts pixel centres at +0.5 (OpenGL window coordinates), like the files do
        cam = pr.IntrinsicsCamera(fx=k[0, 0], fy=k[1, 1], cx=k[0, 2] + 0.5, cy=k[1, 2] + 0.5,
                                  znear=znear, zfar=zfar)
        if self._cam_node is not None:
            self._scene.remove_node(self._cam_node)
        self._cam_node = self._scene.add(cam, pose=camera.opencv_to_opengl(c2w))
        color, depth = self._r.render(self._scene)
        h, w = self.height, self.width
        rgb = color[..., :3].astype(np.float32).reshape(h, s, w, s, 3).mean(axis=(1, 3)) / 255.0
        depth = np.asarray(depth, np.float32)[s // 2::s, s // 2::s]
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0.0))
        return rgb, depth

    def close(self):
        if self._r is not None:
            self._r.delete()
            self._r = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
