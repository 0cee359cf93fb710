"""Exact CPU rendering of a `Scene` by vectorised ray casting (numpy).

Cameras follow the library conventions: world-to-camera ``cam_from_world (4, 4)``, camera axes x
right, y down, z forward; intrinsics ``K (3, 3)`` with (0, 0) the centre of the top-left pixel.
Each quad is intersected only with the rays of its projected bounding box (after clipping to the
near plane); the closest hit per pixel wins, so occlusion and depth are exact for the geometry.
Depth is the z coordinate in the camera frame (metres), 0 where a ray hits nothing (sky).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .appearance import Appearance, appearance
from .scene import Scene
from .textures import MATERIALS, Material, fbm

NEAR = 0.05


@dataclass(frozen=True)
class Hits:
    """Per-pixel ray-cast result: ``depth (H, W)`` z-depth or 0, ``surface (H, W)`` quad index or
    -1, ``a, b (H, W)`` surface coordinates of the hit (metres, undefined where surface is -1)."""

    depth: np.ndarray
    surface: np.ndarray
    a: np.ndarray
    b: np.ndarray


@dataclass(frozen=True)
class RenderedView:
    """One rendered view: ``image (H, W, 3)`` float32 RGB in [0, 1], ``depth (H, W)`` float32
    z-depth (0 = sky), ``surface (H, W)`` int32 quad index (-1 = sky), ``K (3, 3)``,
    ``cam_from_world (4, 4)`` (float64) and the condition name."""

    image: np.ndarray
    depth: np.ndarray
    surface: np.ndarray
    K: np.ndarray
    cam_from_world: np.ndarray
    condition: str


def pinhole_K(width: int, height: int, fov_deg: float = 60.0) -> np.ndarray:
    """PINHOLE intrinsics (3, 3) with square pixels, horizontal field of view ``fov_deg`` and the
    principal point at the image centre ((W - 1) / 2, (H - 1) / 2 in pixel-centre convention)."""
    f = 0.5 * width / np.tan(np.radians(fov_deg) / 2)
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], np.float64)


def camera_pose(
    centre, yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0
) -> np.ndarray:
    """World-to-camera (4, 4) of a camera at ``centre (3,)`` (world z up) looking at heading
    ``yaw_deg`` (from +x towards +y), tilted up by ``pitch_deg`` and rolled by ``roll_deg``."""
    yaw, pitch, roll = np.radians([yaw_deg, pitch_deg, roll_deg])
    forward = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = np.cos(roll), np.sin(roll)
    roll_m = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    R = roll_m @ np.stack([right, down, forward])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ np.asarray(centre, np.float64)
    return T


def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Clip a convex polygon (P, 3) in the camera frame to z >= NEAR (Sutherland-Hodgman)."""
    out = []
    for i in range(len(poly)):
        p, q = poly[i], poly[(i + 1) % len(poly)]
        if p[2] >= NEAR:
            out.append(p)
        if (p[2] >= NEAR) != (q[2] >= NEAR):
            s = (NEAR - p[2]) / (q[2] - p[2])
            out.append(p + s * (q - p))
    return np.asarray(out)


def _validate(cam_from_world: np.ndarray, K: np.ndarray, size: tuple[int, int]) -> None:
    if np.shape(cam_from_world) != (4, 4) or np.shape(K) != (3, 3):
        raise ValueError(
            f"expected cam_from_world (4, 4) and K (3, 3), got {np.shape(cam_from_world)}"
            f" and {np.shape(K)}"
        )
    if len(size) != 2 or min(size) < 1:
        raise ValueError(f"size must be (width, height) >= 1, got {size}")


def raycast(scene: Scene, cam_from_world: np.ndarray, K: np.ndarray, size: tuple[int, int]) -> Hits:
    """Closest surface per pixel of a ``size = (W, H)`` PINHOLE view; see `Hits`."""
    _validate(cam_from_world, K, size)
    width, height = size
    R, t = cam_from_world[:3, :3].astype(np.float32), cam_from_world[:3, 3].astype(np.float32)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    depth = np.full((height, width), np.inf, np.float32)
    surface = np.full((height, width), -1, np.int32)
    a_map = np.zeros((height, width), np.float32)
    b_map = np.zeros((height, width), np.float32)
    corners = scene.corners() @ R.T + t  # (M, 4, 3)
    origins = scene.origins @ R.T + t
    normals, us, vs = scene.normals @ R.T, scene.u @ R.T, scene.v @ R.T
    offsets = np.einsum("md,md->m", normals, origins)  # plane: n . p = offset
    for m in np.flatnonzero(offsets < 0):  # front-facing: the camera is on the normal's side
        poly = corners[m]
        if poly[:, 2].max() <= NEAR:
            continue
        if poly[:, 2].min() < NEAR:
            poly = _clip_near(poly)
        px = fx * poly[:, 0] / poly[:, 2] + cx
        py = fy * poly[:, 1] / poly[:, 2] + cy
        x0, x1 = max(int(np.floor(px.min())), 0), min(int(np.ceil(px.max())), width - 1)
        y0, y1 = max(int(np.floor(py.min())), 0), min(int(np.ceil(py.max())), height - 1)
        if x0 > x1 or y0 > y1:
            continue
        X = ((np.arange(x0, x1 + 1, dtype=np.float32) - cx) / fx)[None, :]
        Y = ((np.arange(y0, y1 + 1, dtype=np.float32) - cy) / fy)[:, None]
        n, u, v, o = normals[m], us[m], vs[m], origins[m]
        with np.errstate(divide="ignore", invalid="ignore"):
            z = offsets[m] / (n[0] * X + n[1] * Y + n[2])
        a = z * (u[0] * X + u[1] * Y + u[2]) - u @ o
        b = z * (v[0] * X + v[1] * Y + v[2]) - v @ o
        window = (slice(y0, y1 + 1), slice(x0, x1 + 1))
        la, lb = scene.sizes[m]
        hit = (z > NEAR) & (z < depth[window]) & (a >= 0) & (a <= la) & (b >= 0) & (b <= lb)
        depth[window][hit] = z[hit]
        surface[window][hit] = m
        a_map[window][hit] = a[hit]
        b_map[window][hit] = b[hit]
    depth[surface < 0] = 0.0
    return Hits(depth, surface, a_map, b_map)


def _pixel_rays(flat_index: np.ndarray, width: int, height: int, K: np.ndarray) -> np.ndarray:
    """Camera-frame rays (N, 3) with z = 1 through the pixels of row-major ``flat_index`` (N,)."""
    x = ((np.arange(width, dtype=np.float32) - K[0, 2]) / K[0, 0]).astype(np.float32)
    y = ((np.arange(height, dtype=np.float32) - K[1, 2]) / K[1, 1]).astype(np.float32)
    rays = np.ones((flat_index.size, 3), np.float32)
    rays[:, 0] = np.broadcast_to(x[None, :], (height, width)).reshape(-1)[flat_index]
    rays[:, 1] = np.broadcast_to(y[:, None], (height, width)).reshape(-1)[flat_index]
    return rays


def _sky(dirs_world: np.ndarray, look: Appearance, footprint: float) -> np.ndarray:
    """Sky colour (N, 3) for unit ray directions (N, 3): gradient plus clouds on a far plane."""
    elevation = np.clip(dirs_world[:, 2], 0.0, 1.0)
    top, horizon = np.asarray(look.sky_top, np.float32), np.asarray(look.sky_horizon, np.float32)
    sky = horizon + (top - horizon) * np.sqrt(elevation)[:, None]
    scale = 1.0 / np.maximum(dirs_world[:, 2], 0.05)
    cx, cy = dirs_world[:, 0] * scale, dirs_world[:, 1] * scale
    clouds = fbm(cx, cy, np.uint32(7), footprint * scale, 0.8, 5)
    cover = np.clip(2.5 * (clouds - 0.5), 0.0, 1.0) * min(1.0, look.ambient * 1.5)
    return sky + (0.95 - sky) * cover[:, None]


def shade(
    scene: Scene,
    hits: Hits,
    cam_from_world: np.ndarray,
    K: np.ndarray,
    look: Appearance,
) -> np.ndarray:
    """Scene radiance (H, W, 3) of ray-cast ``hits`` under the condition ``look``, exposed and
    clipped to [0, 1], before the sensor effects (`sensor`)."""
    height, width = hits.depth.shape
    R, t = cam_from_world[:3, :3].astype(np.float32), cam_from_world[:3, 3].astype(np.float32)
    f = float(K[0, 0])
    surface = hits.surface.reshape(-1)
    radiance = np.empty((height * width, 3), np.float32)
    sky = np.flatnonzero(surface < 0)
    if sky.size:
        d_world = _pixel_rays(sky, width, height, K) @ R
        d_world /= np.sqrt(np.einsum("nd,nd->n", d_world, d_world))[:, None]
        radiance[sky] = _sky(d_world, look, 1.0 / f)
    idx = np.flatnonzero(surface >= 0)
    m = surface[idx]
    z = hits.depth.reshape(-1)[idx]
    d = _pixel_rays(idx, width, height, K)
    n_world = scene.normals[m]
    d_norm = np.sqrt(np.einsum("nd,nd->n", d, d))
    cos_view = np.abs(np.einsum("nd,nd->n", n_world @ R.T, d)) / d_norm
    footprint = z * d_norm / f / np.maximum(cos_view, 0.2)
    a = hits.a.reshape(-1)[idx] + scene.tex_offsets[m, 0]
    b = hits.b.reshape(-1)[idx] + scene.tex_offsets[m, 1]
    albedo, emission = _albedo(scene, m, a, b, footprint)
    if look.snow > 0:
        up = n_world[:, 2] > 0.7
        patches = fbm(a[up], b[up], scene.seeds[m[up]] + 999, footprint[up], 1.5, 6, gain=0.6)
        cover = np.clip((look.snow - patches) * 8.0 + 0.5, 0.0, 1.0)
        albedo[up] += (0.92 - albedo[up]) * cover[:, None]
    grey = albedo.mean(axis=1, keepdims=True)
    albedo = (grey + look.saturation * (albedo - grey)) * np.asarray(look.tint, np.float32)
    p_world = (d * z[:, None] - t) @ R if look.lamps > 0 else None
    irradiance = _irradiance(scene, look, n_world, p_world)
    radiance[idx] = albedo * irradiance + look.emission * emission
    return np.clip(radiance.reshape(height, width, 3) * look.exposure, 0.0, 1.0)


def _albedo(
    scene: Scene, m: np.ndarray, a: np.ndarray, b: np.ndarray, footprint: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Albedo and emission (N, 3) of the surface points ``(a, b)`` (N,) of quads ``m`` (N,), seen
    with texel footprints ``footprint`` (N,): their materials, or their photo textures."""
    albedo = np.empty((len(m), 3), np.float32)
    emission = np.zeros((len(m), 3), np.float32)
    materials = scene.materials[m]
    photo = np.zeros(len(m), bool) if scene.photos is None else scene.photos.seed[m] >= 0

    def material(fn, sel, **kwargs):
        ms, fp = m[sel], footprint[sel]
        return fn(a[sel], b[sel], scene.seeds[ms], scene.colors[ms], scene.params[ms], fp, **kwargs)

    for kind, fn in MATERIALS.items():
        sel = np.flatnonzero((materials == kind) & ~photo)
        if sel.size:
            albedo[sel], emission[sel] = material(fn, sel)
    if photo.any():
        p = np.flatnonzero(photo)
        albedo[p] = scene.photos.sample(m[p], a[p], b[p], footprint[p])
    # a photo facade keeps its windows, shop fronts and signs by day and night (a window that is
    # lit at night is a window by day too): the photograph is the wall between them
    sel = np.flatnonzero(photo & (materials == Material.FACADE))
    if sel.size:
        albedo[sel], emission[sel] = material(MATERIALS[Material.FACADE], sel, wall=albedo[sel])
    return albedo, emission


def _irradiance(
    scene: Scene, look: Appearance, n_world: np.ndarray, p_world: np.ndarray | None
) -> np.ndarray:
    """Irradiance (N, 3) of surface points with world normals ``n_world`` (N, 3): ambient and sun
    light, plus the scene's lamps at the points ``p_world`` (N, 3) (None when ``look`` has no
    lamps)."""
    irradiance = look.ambient * (0.75 + 0.25 * n_world[:, 2]) + look.sun * np.clip(
        n_world @ look.sun_direction, 0.0, None
    )
    irradiance = np.repeat(irradiance[:, None], 3, axis=1).astype(np.float32)
    if p_world is not None:
        for position, color in zip(scene.light_positions, scene.light_colors):
            to_light = position - p_world
            r2 = np.einsum("nd,nd->n", to_light, to_light)
            cos = np.clip(np.einsum("nd,nd->n", n_world, to_light), 0.0, None) / np.sqrt(r2)
            irradiance += look.lamps * (cos / (r2 + 0.5))[:, None] * color
    return irradiance


def sensor(image: np.ndarray, look: Appearance, seed: int = 0) -> np.ndarray:
    """Vignetting, gamma, blur, noise and JPEG compression of the condition ``look`` applied to
    an image (H, W, 3) in [0, 1]; ``seed`` seeds the noise."""
    if look.vignetting > 0:
        height, width = image.shape[:2]
        y, x = np.ogrid[-1.0 : 1.0 : height * 1j, -1.0 : 1.0 : width * 1j]
        image = (
            image * (1.0 - 0.5 * look.vignetting * (x * x + y * y)).astype(np.float32)[..., None]
        )
    if look.gamma != 1.0:
        image **= look.gamma
    if look.blur_sigma > 0:
        image = cv2.GaussianBlur(image, (0, 0), look.blur_sigma)
    rng = np.random.default_rng(seed)
    if look.shot_noise > 0:
        image = image + np.sqrt(image) * look.shot_noise * rng.standard_normal(
            image.shape, np.float32
        )
    if look.noise_std > 0:
        image = image + look.noise_std * rng.standard_normal(image.shape, np.float32)
    image = np.clip(image, 0.0, 1.0).astype(np.float32)
    if look.jpeg_quality > 0:
        encoded = cv2.imencode(
            ".jpg",
            np.round(image[..., ::-1] * 255).astype(np.uint8),
            [cv2.IMWRITE_JPEG_QUALITY, int(look.jpeg_quality)],
        )[1]
        image = cv2.imdecode(encoded, cv2.IMREAD_COLOR)[..., ::-1].astype(np.float32) / 255
    return image


def render(
    scene: Scene,
    cam_from_world: np.ndarray,
    K: np.ndarray,
    size: tuple[int, int],
    condition: str | Appearance = "day",
    seed: int = 0,
    supersample: int = 1,
) -> RenderedView:
    """Render RGB and depth of ``scene`` for one view.

    Args:
        scene: the scene.
        cam_from_world: world-to-camera (4, 4).
        K: PINHOLE intrinsics (3, 3), pixel-centre convention.
        size: (width, height) in pixels.
        condition: an `Appearance` or a preset name (see `appearance.CONDITIONS`).
        seed: seed of the sensor noise.
        supersample: shade ``supersample**2`` samples per pixel (anti-aliasing; cost grows as
            its square). Depth and surface stay those of the pixel centres.
    """
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    look = condition if isinstance(condition, Appearance) else appearance(condition)
    hits = raycast(scene, cam_from_world, K, size)
    if supersample == 1:
        radiance = shade(scene, hits, cam_from_world, K, look)
    else:  # shade s x s samples per pixel, then average them (cv2 area resampling)
        s = supersample
        K_fine = np.array(K, np.float64)
        K_fine[:2] *= s
        K_fine[:2, 2] += (s - 1) / 2  # pixel-centre convention: c' = (c + 0.5) s - 0.5
        fine_size = (size[0] * s, size[1] * s)
        fine = raycast(scene, cam_from_world, K_fine, fine_size)
        radiance = shade(scene, fine, cam_from_world, K_fine, look)
        radiance = cv2.resize(radiance, size, interpolation=cv2.INTER_AREA)
    image = sensor(radiance, look, seed)
    return RenderedView(
        image,
        hits.depth,
        hits.surface,
        np.asarray(K, np.float64),
        np.asarray(cam_from_world, np.float64),
        look.name,
    )


def distort_normalized(xy: np.ndarray, dist) -> np.ndarray:
    """OPENCV radial-tangential distortion (k1, k2, p1, p2) of normalized points (N, 2)."""
    k1, k2, p1, p2 = dist
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2
    return np.stack(
        [
            x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
            y * radial + 2 * p2 * x * y + p1 * (r2 + 2 * y * y),
        ],
        1,
    )


def undistort_normalized(xy_distorted: np.ndarray, dist, iterations: int = 30) -> np.ndarray:
    """Inverse of `distort_normalized` by fixed-point iterations, (N, 2) -> (N, 2)."""
    xy = xy_distorted.copy()
    for _ in range(iterations):
        xy = xy + (xy_distorted - distort_normalized(xy, dist))
    return xy


def render_distorted(
    scene: Scene,
    cam_from_world: np.ndarray,
    K: np.ndarray,
    dist,
    size: tuple[int, int],
    condition: str | Appearance = "day",
    seed: int = 0,
    supersample: int = 1,
) -> RenderedView:
    """Render through an OPENCV camera: intrinsics ``K (3, 3)`` (pixel-centre convention) and
    distortion ``dist = (k1, k2, p1, p2)``; SIMPLE_RADIAL is ``(k, 0, 0, 0)``.

    A pinhole view with the same focal lengths, large enough to cover the distorted field of view,
    is rendered and resampled at the undistorted position of every output pixel (bilinear for the
    image, nearest for the surface); depth is then intersected exactly along each pixel's ray.
    """
    width, height = size
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    xy_d = np.stack([(xs.ravel() - K[0, 2]) / K[0, 0], (ys.ravel() - K[1, 2]) / K[1, 1]], 1)
    xy = undistort_normalized(xy_d, tuple(float(d) for d in dist))
    fx, fy = K[0, 0], K[1, 1]
    lo, hi = xy.min(0), xy.max(0)
    K_pinhole = np.array([[fx, 0, 1 - fx * lo[0]], [0, fy, 1 - fy * lo[1]], [0, 0, 1]])
    pinhole_size = (int(np.ceil(fx * (hi[0] - lo[0]))) + 3, int(np.ceil(fy * (hi[1] - lo[1]))) + 3)
    view = render(scene, cam_from_world, K_pinhole, pinhole_size, condition, seed, supersample)
    map_x = (fx * xy[:, 0] + K_pinhole[0, 2]).reshape(height, width).astype(np.float32)
    map_y = (fy * xy[:, 1] + K_pinhole[1, 2]).reshape(height, width).astype(np.float32)
    image = cv2.remap(view.image, map_x, map_y, cv2.INTER_LINEAR)
    surface = cv2.remap(view.surface.astype(np.float32), map_x, map_y, cv2.INTER_NEAREST)
    surface = surface.astype(np.int32).ravel()
    # exact depth along each pixel's own ray, on the surface found there
    hit = surface >= 0
    m = surface[hit]
    R, t = view.cam_from_world[:3, :3], view.cam_from_world[:3, 3]
    n_cam = scene.normals[m] @ R.T
    offset = np.einsum("nd,nd->n", n_cam, scene.origins[m] @ R.T + t)
    rays = np.concatenate([xy[hit], np.ones((len(m), 1))], 1)
    depth = np.zeros(width * height, np.float32)
    depth[hit] = offset / np.einsum("nd,nd->n", n_cam, rays)
    return RenderedView(
        image,
        depth.reshape(height, width),
        surface.reshape(height, width),
        np.asarray(K, np.float64),
        view.cam_from_world,
        view.condition,
    )
