"""The three scene families, each a pure function of a NumPy generator.

* ``object`` (DeepVoxels-style): one textured object at the origin, of a named kind (`OBJECTS`).
* ``room`` (SynSin-style): a box room with textured walls, floor and ceiling and several textured
  objects of varied shapes along the walls, lit by point lights.
* ``category`` (RGBD-GAN-style): procedural cars built from boxes and cylinders with random
  proportions, colours and textures.

Textures come from the sample images scikit-image ships in its wheel and from procedural patterns;
meshes from trimesh primitives. Nothing is downloaded. The world is z-up (`nvs_jax.camera`).
"""

from __future__ import annotations

import functools

import numpy as np

from nvs_jax.data.render import Light, MeshItem, SceneSpec, textured_mesh

__all__ = ["OBJECTS", "texture", "object_scene", "room_scene", "car_scene", "room_bounds"]

TEXTURE_SIZE = 256
_COLOR_SAMPLES = ("astronaut", "chelsea", "coffee", "rocket", "immunohistochemistry", "colorwheel")
_GRAY_SAMPLES = ("brick", "grass", "gravel", "camera", "moon", "coins", "clock", "page", "text")
_PROCEDURAL = ("checker", "stripes", "noise", "tiles")
TEXTURES = _COLOR_SAMPLES + _GRAY_SAMPLES + _PROCEDURAL


@functools.lru_cache(maxsize=None)
def _sample_image(name: str) -> np.ndarray:
    import skimage.data
    from PIL import Image

    img = getattr(skimage.data, name)()
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    img = img[..., :3]
    s = min(img.shape[:2])  # centre square, then a fixed size so meshes carry comparable detail
    y0, x0 = (img.shape[0] - s) // 2, (img.shape[1] - s) // 2
    img = Image.fromarray(np.ascontiguousarray(img[y0:y0 + s, x0:x0 + s]))
    return np.asarray(img.resize((TEXTURE_SIZE, TEXTURE_SIZE), Image.BILINEAR), np.uint8)


def _procedural(name: str, rng: np.random.Generator) -> np.ndarray:
    n = TEXTURE_SIZE
    c1, c2 = rng.uniform(0.1, 1.0, 3), rng.uniform(0.1, 1.0, 3)
    y, x = np.mgrid[0:n, 0:n] / n
    if name == "checker":
        k = int(rng.integers(4, 12))
        t = ((np.floor(x * k) + np.floor(y * k)) % 2)[..., None]
    elif name == "stripes":
        k, ang = rng.uniform(3, 10), rng.uniform(0, np.pi)
        t = (0.5 + 0.5 * np.sin(2 * np.pi * k * (x * np.cos(ang) + y * np.sin(ang))))[..., None]
    elif name == "tiles":
        k = int(rng.integers(3, 8))
        fx, fy = (x * k) % 1.0, (y * k) % 1.0
        t = ((fx > 0.06) & (fy > 0.06)).astype(np.float64)[..., None]
    elif name == "noise":  # smooth value noise: sum of upsampled random grids (tiles seamlessly)
        t = np.zeros((n, n))
        for octave, amp in ((4, 0.5), (8, 0.3), (16, 0.2)):
            g = rng.uniform(0, 1, (octave, octave))
            xi = x * octave
            yi = y * octave
            x0, y0 = np.floor(xi).astype(int), np.floor(yi).astype(int)
            fx, fy = xi - x0, yi - y0
            x1, y1 = (x0 + 1) % octave, (y0 + 1) % octave
            top = g[y0, x0] * (1 - fx) + g[y0, x1] * fx
            bot = g[y1, x0] * (1 - fx) + g[y1, x1] * fx
            t += amp * (top * (1 - fy) + bot * fy)
        t = t[..., None]
    else:
        raise ValueError(f"unknown procedural texture {name!r}")
    return np.clip(255 * (c1 * t + c2 * (1 - t)), 0, 255).astype(np.uint8)


def texture(rng: np.random.Generator, name: str | None = None) -> np.ndarray:
    """[256, 256, 3] uint8 texture: ``name`` from `TEXTURES`, or a random one. Gray samples get a tint."""
    name = TEXTURES[int(rng.integers(len(TEXTURES)))] if name is None else name
    if name in _PROCEDURAL:
        return _procedural(name, rng)
    if name not in TEXTURES:
        raise ValueError(f"unknown texture {name!r}; choose from {TEXTURES}")
    img = _sample_image(name)
    if name in _GRAY_SAMPLES:
        tint = rng.uniform(0.35, 1.0, 3)
        img = np.clip(img * tint, 0, 255).astype(np.uint8)
    return img


# --------------------------------------------------------------------------------------------------
# Geometry helpers


def _transform(mesh, *, translate=(0.0, 0.0, 0.0), yaw: float = 0.0):
    import trimesh

    m = mesh.copy()
    t = trimesh.transformations.rotation_matrix(yaw, [0, 0, 1])
    t[:3, 3] = translate
    m.apply_transform(t)
    return m


def _primitive(kind: str, size: float, rng: np.random.Generator):
    """A trimesh primitive of roughly ``size`` extent standing on z = 0 (base at the origin)."""
    import trimesh.creation as tc

    if kind == "box":
        ext = size * rng.uniform(0.5, 1.0, 3)
        m = tc.box(extents=ext)
        m.apply_translation([0, 0, ext[2] / 2])
    elif kind == "cylinder":
        r, h = size * rng.uniform(0.2, 0.45), size * rng.uniform(0.5, 1.2)
        m = tc.cylinder(radius=r, height=h, sections=32)
        m.apply_translation([0, 0, h / 2])
    elif kind == "sphere":
        r = size * rng.uniform(0.3, 0.5)
        m = tc.icosphere(subdivisions=3, radius=r)
        m.apply_translation([0, 0, r])
    elif kind == "cone":
        r, h = size * rng.uniform(0.25, 0.45), size * rng.uniform(0.6, 1.2)
        m = tc.cone(radius=r, height=h, sections=32)
    elif kind == "capsule":
        r, h = size * rng.uniform(0.15, 0.3), size * rng.uniform(0.3, 0.8)
        m = tc.capsule(height=h, radius=r, count=[24, 24])
        m.apply_translation([0, 0, h / 2 + r])
    elif kind == "torus":
        R = size * rng.uniform(0.25, 0.4)
        m = tc.torus(major_radius=R, minor_radius=R * rng.uniform(0.25, 0.45), major_sections=48, minor_sections=24)
        m.apply_translation([0, 0, R * 0.45])
    else:
        raise ValueError(kind)
    return m


def _lights_object() -> list[Light]:
    # fixed in the world so that shading is the same from every view (a Lambertian scene)
    return [Light("directional", intensity=2.5, direction=(-0.4, -0.3, -1.0)),
            Light("directional", intensity=1.2, direction=(0.8, 0.5, -0.3)),
            Light("directional", intensity=0.8, direction=(-0.2, 1.0, 0.2))]


# --------------------------------------------------------------------------------------------------
# object


def _obj_cube(rng):
    import trimesh.creation as tc

    return [(tc.box(extents=[1.2, 1.2, 1.2]), texture(rng, "astronaut"), 0.8, False)]


def _obj_sphere(rng):
    import trimesh.creation as tc

    return [(tc.icosphere(subdivisions=4, radius=0.75), texture(rng, "coffee"), 0.9, True)]


def _obj_vase(rng):
    import trimesh.creation as tc

    z = np.linspace(-0.8, 0.8, 24)
    r = 0.35 + 0.2 * np.sin(2.2 * z + 1.0) + 0.1 * np.cos(5 * z)
    profile = np.stack([np.concatenate([[0.0], r, [0.0]]), np.concatenate([[z[0]], z, [z[-1]]])], -1)
    return [(tc.revolve(profile, sections=48), texture(rng, "rocket"), 1.0, True)]


def _obj_chair(rng):
    import trimesh.creation as tc

    parts = [tc.box(extents=[0.9, 0.9, 0.1]).apply_translation([0, 0, 0.0])]
    for sx in (-0.38, 0.38):
        for sy in (-0.38, 0.38):
            parts.append(tc.box(extents=[0.1, 0.1, 0.75]).apply_translation([sx, sy, -0.42]))
    parts.append(tc.box(extents=[0.1, 0.9, 0.85]).apply_translation([-0.4, 0, 0.47]))
    tex = texture(rng, "brick")
    return [(p, tex, 1.5, False) for p in parts]


def _obj_pedestal(rng):
    import trimesh.creation as tc

    items = [
        (tc.cylinder(radius=0.55, height=0.3, sections=40).apply_translation([0, 0, -0.65]), texture(rng, "gravel"), 1.5, True),
        (tc.box(extents=[0.55, 0.55, 0.8]).apply_translation([0, 0, -0.1]), texture(rng, "chelsea"), 1.0, False),
        (tc.icosphere(subdivisions=3, radius=0.3).apply_translation([0, 0, 0.6]), texture(rng, "colorwheel"), 1.2, True),
        (tc.cone(radius=0.15, height=0.3, sections=24).apply_translation([0.35, 0.0, 0.3]), texture(rng, "checker"), 2.0, True),
    ]
    return items


def _obj_mug(rng):
    import trimesh.creation as tc

    body = tc.cylinder(radius=0.5, height=1.1, sections=48)
    handle = tc.torus(major_radius=0.32, minor_radius=0.08, major_sections=32, minor_sections=16)
    handle.apply_transform(np.array([[1, 0, 0, 0.55], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], float))
    return [(body, texture(rng, "immunohistochemistry"), 1.0, True), (handle, texture(rng, "stripes"), 2.0, True)]


OBJECTS = {"cube": _obj_cube, "sphere": _obj_sphere, "vase": _obj_vase, "chair": _obj_chair,
           "pedestal": _obj_pedestal, "mug": _obj_mug}


def object_scene(name: str, rng: np.random.Generator) -> SceneSpec:
    """One textured object of kind ``name`` centred at the origin, inside a sphere of radius ~1."""
    if name not in OBJECTS:
        raise ValueError(f"unknown object {name!r}; choose from {sorted(OBJECTS)}")
    meshes = [textured_mesh(m, tex, texture_scale=s, smooth=smooth) for m, tex, s, smooth in OBJECTS[name](rng)]
    return SceneSpec(meshes=meshes, lights=_lights_object(), ambient=0.5)


# --------------------------------------------------------------------------------------------------
# room


def room_bounds(rng: np.random.Generator) -> np.ndarray:
    """[3] room size (x, y, z) in metres, drawn first from the room's generator."""
    return np.array([rng.uniform(4.0, 6.0), rng.uniform(4.0, 6.0), rng.uniform(2.5, 3.0)])


def _quad(corners: np.ndarray):
    import trimesh

    return trimesh.Trimesh(vertices=corners, faces=[[0, 1, 2], [0, 2, 3]], process=False)


def room_scene(rng: np.random.Generator, *, num_objects: tuple[int, int] = (4, 8)) -> tuple[SceneSpec, np.ndarray]:
    """A room centred at the origin on z = 0 with 4 walls, floor, ceiling and objects along the walls.

    Returns the scene and the room size [3]. The middle of the room (|x|, |y| < 1.1 m) is kept free
    for cameras.
    """
    sx, sy, sz = room_bounds(rng)
    hx, hy = sx / 2, sy / 2
    c = np.array
    quads = [  # each quad wound to face into the room
        c([[-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0], [-hx, hy, 0]]),          # floor
        c([[-hx, -hy, sz], [-hx, hy, sz], [hx, hy, sz], [hx, -hy, sz]]),      # ceiling
        c([[-hx, -hy, 0], [-hx, hy, 0], [-hx, hy, sz], [-hx, -hy, sz]]),      # wall x-
        c([[hx, -hy, 0], [hx, -hy, sz], [hx, hy, sz], [hx, hy, 0]]),          # wall x+
        c([[-hx, -hy, 0], [-hx, -hy, sz], [hx, -hy, sz], [hx, -hy, 0]]),      # wall y-
        c([[-hx, hy, 0], [hx, hy, 0], [hx, hy, sz], [-hx, hy, sz]]),          # wall y+
    ]
    meshes = []
    for q in quads:
        meshes.append(textured_mesh(_quad(q), texture(rng), texture_scale=rng.uniform(0.25, 0.6), smooth=False))
    kinds = ("box", "cylinder", "sphere", "cone", "capsule", "torus")
    n = int(rng.integers(num_objects[0], num_objects[1] + 1))
    for _ in range(n):
        kind = kinds[int(rng.integers(len(kinds)))]
        size = rng.uniform(0.5, 1.3)
        m = _primitive(kind, size, rng)
        # a spot in the ring between the free middle and the walls
        for _try in range(20):
            x, y = rng.uniform(-hx + 0.4, hx - 0.4), rng.uniform(-hy + 0.4, hy - 0.4)
            if max(abs(x), abs(y)) > 1.1 + size / 2:
                break
        lift = rng.uniform(0.0, 0.6) if rng.uniform() < 0.25 else 0.0  # some float (shelves, lamps)
        m = _transform(m, translate=(x, y, lift), yaw=rng.uniform(0, 2 * np.pi))
        meshes.append(textured_mesh(m, texture(rng), texture_scale=rng.uniform(1.0, 3.0),
                                    smooth=kind in ("sphere", "cylinder", "cone", "capsule", "torus")))
    lights = [Light("point", intensity=float(rng.uniform(3.0, 5.0)),
                    position=(float(rng.uniform(-hx, hx) * 0.5), float(rng.uniform(-hy, hy) * 0.5), sz - 0.9))
              for _ in range(2)]
    lights.append(Light("directional", intensity=0.6, direction=(0.3, 0.2, -1.0)))
    return SceneSpec(meshes=meshes, lights=lights, ambient=0.35), np.array([sx, sy, sz])


# --------------------------------------------------------------------------------------------------
# category: cars


def car_scene(rng: np.random.Generator) -> SceneSpec:
    """A procedural car centred at the origin, length ~0.5 along x, standing on z = -0.12.

    Body and cabin are boxes, four cylinder wheels; proportions, colours and textures are random.
    """
    import trimesh.creation as tc

    length = rng.uniform(0.42, 0.55)
    width = length * rng.uniform(0.38, 0.5)
    body_h = length * rng.uniform(0.16, 0.24)
    wheel_r = length * rng.uniform(0.1, 0.14)
    ground = -0.12
    body_z = ground + wheel_r * 1.1 + body_h / 2
    cabin_l = length * rng.uniform(0.35, 0.6)
    cabin_h = body_h * rng.uniform(0.7, 1.2)
    cabin_x = length * rng.uniform(-0.15, 0.1)
    body_color = rng.uniform(0.1, 1.0, 3)
    body_tex = texture(rng, ("noise", "stripes", "checker", "brick", "gravel", "tiles")[int(rng.integers(6))])
    cabin_tex = texture(rng, ("text", "page", "camera", "noise")[int(rng.integers(4))])
    parts = [
        (tc.box(extents=[length, width, body_h]).apply_translation([0, 0, body_z]), body_tex, body_color, 2.0, False),
        (tc.box(extents=[cabin_l, width * rng.uniform(0.8, 0.95), cabin_h])
         .apply_translation([cabin_x, 0, body_z + body_h / 2 + cabin_h / 2]), cabin_tex,
         rng.uniform(0.4, 1.0, 3), 3.0, False),
    ]
    wheel_tex = texture(rng, "tiles")
    rot = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], float)  # axis along y
    for fx in (-0.32, 0.32):
        for fy in (-1, 1):
            w = tc.cylinder(radius=wheel_r, height=width * 0.18, sections=24)
            w.apply_transform(rot)
            w.apply_translation([fx * length, fy * (width / 2), ground + wheel_r])
            parts.append((w, wheel_tex, (0.25, 0.25, 0.25), 4.0, False))
    meshes = [textured_mesh(m, tex, texture_scale=s, tint=tuple(col), smooth=sm) for m, tex, col, s, sm in parts]
    yaw_light = rng.uniform(0, 2 * np.pi)
    lights = [Light("directional", intensity=3.0, direction=(np.cos(yaw_light), np.sin(yaw_light), -1.0)),
              Light("directional", intensity=1.5, direction=(-np.cos(yaw_light), -np.sin(yaw_light), -0.3))]
    return SceneSpec(meshes=meshes, lights=lights, ambient=0.6)
