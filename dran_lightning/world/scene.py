"""Procedural scenes made of textured rectangles (planes and boxes), in metres, world z up.

A `Scene` is a flat table of M rectangles ("quads"): each has an origin corner ``origins (M, 3)``,
orthonormal in-plane axes ``u, v (M, 3)``, extents ``sizes (M, 2)`` along them, a unit normal
``u x v``, and a material with its per-quad seed, palette and parameters (see `textures`). The
texture coordinates of a point ``origin + a u + b v`` are ``(a, b) + tex_offsets``. Scenes also
carry point lights (street lamps, ceiling lights: used at night) and a camera path with the yaw
offsets that reference views cycle through. Everything is deterministic from the seed. A scene
may also carry photo textures for some quads (``photos``, added by `photos.assign_photos`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from .textures import Material

SceneKind = Literal["street", "room", "courtyard"]


class QuadTextures(Protocol):
    """Textures that replace the procedural albedo of some quads (``photos.PhotoLayer``)."""

    seed: np.ndarray  # (M,) int64: >= 0 where the quad is textured, -1 where procedural

    def sample(self, quad: np.ndarray, a: np.ndarray, b: np.ndarray, footprint: np.ndarray):
        """Albedo (N, 3) of quads ``quad (N,)`` at texture coordinates ``a, b (N,)`` (metres)
        seen with ``footprint (N,)`` metres per pixel."""


@dataclass(frozen=True)
class Scene:
    """Rectangles, lights and a camera path; see the module docstring for the fields' meaning."""

    kind: str
    seed: int
    origins: np.ndarray  # (M, 3)
    u: np.ndarray  # (M, 3)
    v: np.ndarray  # (M, 3)
    sizes: np.ndarray  # (M, 2)
    normals: np.ndarray  # (M, 3)
    materials: np.ndarray  # (M,) int, `Material`
    seeds: np.ndarray  # (M,) uint32
    colors: np.ndarray  # (M, 3, 3)
    params: np.ndarray  # (M, 4)
    tex_offsets: np.ndarray  # (M, 2)
    light_positions: np.ndarray  # (L, 3)
    light_colors: np.ndarray  # (L, 3)
    path: np.ndarray  # (K, 3) camera-centre waypoints (polyline; closed if first == last)
    yaw_offsets_deg: tuple[float, ...]  # headings relative to the path tangent, cycled by db views
    photos: QuadTextures | None = None  # photo textures of some quads (`photos.assign_photos`)

    @property
    def num_quads(self) -> int:
        return len(self.origins)

    def corners(self) -> np.ndarray:
        """Quad corners in the world frame, (M, 4, 3), in order 0, u, u+v, v."""
        du = self.u * self.sizes[:, :1]
        dv = self.v * self.sizes[:, 1:]
        o = self.origins
        return np.stack([o, o + du, o + du + dv, o + dv], axis=1)


class _Builder:
    """Accumulates quads; `box` adds the faces of an axis-aligned box (outward normals)."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.rows: list[tuple] = []
        self.lights: list[tuple[np.ndarray, np.ndarray]] = []

    def palette(self, material: Material) -> np.ndarray:
        rng = self.rng
        if material == Material.GROUND:
            asphalt = np.full(3, rng.uniform(0.25, 0.4)) * rng.uniform(0.9, 1.1, 3)
            return np.stack([asphalt, rng.uniform(0.35, 0.75, 3), rng.uniform(0.35, 0.75, 3)])
        base = rng.uniform(0.25, 0.85, 3)
        second = np.clip(base * rng.uniform(0.6, 1.3, 3), 0.05, 0.95)
        return np.stack([base, second, rng.uniform(0.1, 0.95, 3)])

    def quad(
        self,
        origin,
        u,
        v,
        size,
        material: Material,
        params=(0.0, 0.0, 0.0, 0.0),
        colors=None,
        seed=None,
        tex_offset=(0.0, 0.0),
    ):
        colors = self.palette(material) if colors is None else colors
        seed = int(self.rng.integers(0, 2**31)) if seed is None else seed
        self.rows.append((origin, u, v, size, material, seed, colors, params, tex_offset))

    def box(
        self,
        lo,
        hi,
        material: Material,
        params=(0.0, 0.0, 0.0, 0.0),
        faces="xXyYzZ",
        inward: bool = False,
    ):
        """Faces of the box [lo, hi]: x/X = min/max x side, y/Y, z/Z; one palette and seed per box.

        Side faces have u horizontal and v = +z, so texture ``b`` is the height above ``lo[2]``.
        """
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        colors, seed = self.palette(material), int(self.rng.integers(0, 2**31))
        ex, ey, ez = np.eye(3)
        dx, dy, dz = hi - lo
        # (origin, u, v, size, tex offset along u) with u x v pointing outwards
        table = {
            "x": ((lo[0], hi[1], lo[2]), -ey, ez, (dy, dz), 0.0),
            "X": ((hi[0], lo[1], lo[2]), ey, ez, (dy, dz), dy + dx),
            "y": ((lo[0], lo[1], lo[2]), ex, ez, (dx, dz), dy),
            "Y": ((hi[0], hi[1], lo[2]), -ex, ez, (dx, dz), 2 * dy + dx),
            "z": ((lo[0], hi[1], lo[2]), ex, -ey, (dx, dy), 0.0),
            "Z": ((lo[0], lo[1], hi[2]), ex, ey, (dx, dy), 0.0),
        }
        for face in faces:
            origin, u, v, size, offset = table[face]
            origin = np.asarray(origin, float)
            if inward:  # flip the winding so that the normal points into the box
                origin, u = origin + u * size[0], -u
            self.quad(origin, u, v, size, material, params, colors, seed, (offset, 0.0))

    def light(self, position, color):
        self.lights.append((np.asarray(position, float), np.asarray(color, float)))

    def build(
        self, kind: str, seed: int, path: np.ndarray, yaw_offsets: tuple[float, ...]
    ) -> Scene:
        cols = list(zip(*self.rows))
        origins, u, v = (np.asarray(c, np.float32) for c in cols[:3])
        lights = self.lights or [(np.zeros(3), np.zeros(3))]
        return Scene(
            kind=kind,
            seed=seed,
            origins=origins,
            u=u,
            v=v,
            sizes=np.asarray(cols[3], np.float32),
            normals=np.cross(u, v).astype(np.float32),
            materials=np.asarray(cols[4], np.int64),
            seeds=np.asarray(cols[5], np.uint32),
            colors=np.asarray(cols[6], np.float32),
            params=np.asarray(cols[7], np.float32),
            tex_offsets=np.asarray(cols[8], np.float32),
            light_positions=np.asarray([p for p, _ in lights], np.float32),
            light_colors=np.asarray([c for _, c in lights], np.float32),
            path=np.asarray(path, np.float32),
            yaw_offsets_deg=yaw_offsets,
        )


def _facade_params(rng: np.random.Generator) -> tuple[float, float, float, float]:
    return (
        rng.uniform(1.8, 3.2),
        rng.uniform(2.8, 3.6),
        rng.uniform(0.2, 0.6),
        float(rng.random() < 0.5),
    )


def _building_row(b: _Builder, x0: float, x1: float, y_line: float, side: int, faces: str):
    """Buildings between x0 and x1 whose street facades lie near ``y = y_line`` (side = +-1)."""
    rng, x = b.rng, x0
    while x < x1:
        width = rng.uniform(6.0, 14.0)
        setback = rng.uniform(0.0, 1.5) if rng.random() < 0.4 else 0.0
        depth, height = rng.uniform(8.0, 12.0), rng.uniform(6.0, 18.0)
        near = y_line + side * setback
        ys = sorted((near, near + side * depth))
        b.box(
            (x, ys[0], 0.0),
            (min(x + width, x1), ys[1], height),
            Material.FACADE,
            _facade_params(rng),
            faces=faces,
        )
        x += width + (rng.uniform(1.5, 3.5) if rng.random() < 0.3 else 0.0)


def street(seed: int, length: float = 60.0) -> Scene:
    """A straight street along +x: road, sidewalks, two building rows with alleys, closing
    buildings at both ends, parked vehicles and kiosks, lamp posts (lights at night)."""
    rng = np.random.default_rng(seed)
    b = _Builder(rng)
    half_road, line = 4.0, 6.5
    b.quad(
        (-25.0, -35.0, 0.0),
        (1, 0, 0),
        (0, 1, 0),
        (length + 50.0, 70.0),
        Material.GROUND,
        params=(half_road, 0, 0, 0),
        tex_offset=(-25.0, -35.0),
    )
    _building_row(b, -15.0, length + 15.0, line, +1, faces="xXy")
    _building_row(b, -15.0, length + 15.0, -line, -1, faces="xXY")
    for x_end, face in ((-15.0, "X"), (length + 15.0, "x")):
        lo_x = x_end - 10.0 if face == "X" else x_end
        b.box(
            (lo_x, -line, 0.0),
            (lo_x + 10.0, line, rng.uniform(8.0, 16.0)),
            Material.FACADE,
            _facade_params(rng),
            faces=face,
        )
    for _ in range(int(length / 5)):
        side = rng.choice([-1.0, 1.0])
        x = rng.uniform(-5.0, length + 5.0)
        if rng.random() < 0.6:  # parked vehicle
            y = side * (half_road - 1.1)
            dims = (rng.uniform(3.8, 4.8), 1.8, rng.uniform(1.4, 1.9))
        else:  # kiosk / crate stack on the sidewalk
            y = side * rng.uniform(half_road + 0.8, line - 0.8)
            dims = (rng.uniform(1.0, 2.5), rng.uniform(0.8, 1.6), rng.uniform(0.8, 2.6))
        lo = (x - dims[0] / 2, y - dims[1] / 2, 0.0)
        b.box(lo, (lo[0] + dims[0], lo[1] + dims[1], dims[2]), Material.OBJECT, faces="xXyYZ")
    for x in np.arange(2.0, length, 12.0):
        for side in (-1.0, 1.0):
            y = side * (half_road + 0.4)
            b.box(
                (x - 0.08, y - 0.08, 0.0), (x + 0.08, y + 0.08, 4.5), Material.OBJECT, faces="xXyY"
            )
            b.light((x, y - side * 0.5, 4.4), np.array([1.0, 0.85, 0.6]) * 6.0)
    path = np.array([[0.0, 0.0, 1.6], [length, 0.0, 1.6]])
    return b.build("street", seed, path, (0.0, 40.0, -40.0))


def room(seed: int, size: tuple[float, float, float] = (9.0, 7.0, 3.0)) -> Scene:
    """A room seen from inside: papered walls with posters, a floor, a ceiling, furniture boxes."""
    rng = np.random.default_rng(seed)
    b = _Builder(rng)
    sx, sy, sz = size
    b.box(
        (0, 0, 0),
        (sx, sy, sz),
        Material.WALL,
        params=(rng.random(), float(rng.random() < 0.5), 0, 0),
        faces="xXyY",
        inward=True,
    )
    b.quad(
        (0, 0, 0), (1, 0, 0), (0, 1, 0), (sx, sy), Material.FLOOR, params=(rng.random(), 0, 0, 0)
    )
    b.quad((0, sy, sz), (1, 0, 0), (0, -1, 0), (sx, sy), Material.WALL, params=(0.2, 0.0, 0, 0))
    for _ in range(int(rng.integers(6, 10))):  # furniture along the walls, the centre stays free
        w, d, h = rng.uniform(0.4, 1.8), rng.uniform(0.4, 1.0), rng.uniform(0.4, 2.2)
        if rng.random() < 0.6:
            x, y = rng.uniform(0.2, sx - w - 0.2), rng.choice([0.05, sy - d - 0.05])
        else:
            x, y = rng.choice([0.05, sx - d - 0.05]), rng.uniform(0.2, sy - w - 0.2)
            w, d = d, w
        b.box((x, y, 0.0), (x + w, y + d, h), Material.OBJECT)
    for x in (sx / 3, 2 * sx / 3):
        b.light((x, sy / 2, sz - 0.2), np.array([1.0, 0.95, 0.85]) * 4.0)
    centre = np.array([sx / 2, sy / 2])
    angles = np.linspace(0, 2 * np.pi, 25)
    loop = np.stack(
        [
            centre[0] + 1.2 * np.cos(angles),
            centre[1] + 0.8 * np.sin(angles),
            np.full_like(angles, 1.5),
        ],
        1,
    )
    return b.build("room", seed, loop, (-90.0, -60.0, -120.0))


def courtyard(seed: int, size: float = 30.0) -> Scene:
    """A square courtyard closed by buildings facing inwards, paved ground, benches and kiosks."""
    rng = np.random.default_rng(seed)
    b = _Builder(rng)
    b.quad(
        (-20.0, -20.0, 0.0),
        (1, 0, 0),
        (0, 1, 0),
        (size + 40.0, size + 40.0),
        Material.GROUND,
        params=(0.0, 0, 0, 0),
        tex_offset=(-20.0, -20.0),
    )
    _building_row(b, 0.0, size, 0.0, -1, faces="Y")
    _building_row(b, 0.0, size, size, +1, faces="y")
    for face, lo_x in (("X", -10.0), ("x", size)):
        y = 0.0
        while y < size:
            w = min(rng.uniform(6.0, 12.0), size - y)
            b.box(
                (lo_x, y, 0.0),
                (lo_x + 10.0, y + w, rng.uniform(6.0, 15.0)),
                Material.FACADE,
                _facade_params(rng),
                faces=face,
            )
            y += w
    centre = size / 2
    b.box(
        (centre - 1.2, centre - 1.2, 0.0),
        (centre + 1.2, centre + 1.2, 1.0),
        Material.OBJECT,
        faces="xXyYZ",
    )  # a fountain basin inside the camera loop
    placed = 0
    while placed < 10:  # benches and kiosks outside the camera loop
        x, y = rng.uniform(2.0, size - 4.0, 2)
        if np.hypot(x - centre, y - centre) < 10.0:
            continue
        w, d, h = rng.uniform(0.6, 2.0), rng.uniform(0.5, 1.5), rng.uniform(0.5, 2.4)
        b.box((x, y, 0.0), (x + w, y + d, h), Material.OBJECT, faces="xXyYZ")
        placed += 1
    for x, y in (
        (size / 4, size / 4),
        (3 * size / 4, size / 4),
        (size / 4, 3 * size / 4),
        (3 * size / 4, 3 * size / 4),
    ):
        b.light((x, y, 4.0), np.array([1.0, 0.9, 0.7]) * 8.0)
    angles = np.linspace(0, 2 * np.pi, 49)
    loop = np.stack(
        [centre + 7.0 * np.cos(angles), centre + 7.0 * np.sin(angles), np.full_like(angles, 1.6)], 1
    )
    return b.build("courtyard", seed, loop, (-90.0, -60.0, -120.0, -30.0, -150.0))


SCENES = {"street": street, "room": room, "courtyard": courtyard}


def make_scene(kind: SceneKind, seed: int) -> Scene:
    """Build the scene ``kind`` ("street", "room" or "courtyard") from ``seed``."""
    if kind not in SCENES:
        raise ValueError(f"scene kind must be one of {sorted(SCENES)}, got {kind!r}")
    return SCENES[kind](seed)
