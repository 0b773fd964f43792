"""A JAX z-buffer rasteriser of a triangle mesh into a depth image, with D435-like noise.

Each triangle covers at most a `tile` x `tile` block of pixels from the corner of its
screen bounding box (static shape: F * tile^2 samples); a pixel centre inside the
triangle gets the perspective-correct depth, and the nearest surface wins (scatter-min).
A triangle whose bounding box is larger than the tile is flagged (`overflow`), never
silently cut: raise the tile (`tile_for`) and render again. The table (z = table_height)
fills the background, so the image is what a camera above a table sees.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mfjax.perception.camera import Camera, pixel_rays, project

FAR = 1e3


def tile_for(cam: Camera, vertices, faces, margin: int = 2) -> int:
    """The smallest tile (pixels) that covers every triangle's screen bounding box (host)."""
    uv, _ = project(cam, jnp.asarray(vertices, jnp.float32))
    tri = np.asarray(uv)[np.asarray(faces)]
    ext = np.ceil(tri.max(axis=1) - np.floor(tri.min(axis=1))).max()
    return int(ext) + margin


def table_depth(cam: Camera, table_height: float = 0.0) -> jax.Array:
    """Depth [H, W] of the table plane z = table_height along every pixel ray (FAR where
    the ray misses it)."""
    rays = pixel_rays(cam) @ cam.cam_to_table[:3, :3].T  # table-frame ray per unit depth
    oz = cam.cam_to_table[2, 3]
    t = (table_height - oz) / jnp.where(jnp.abs(rays[..., 2]) > 1e-9, rays[..., 2], -1e-9)
    return jnp.where(t > 0, t, FAR)


def render_depth(cam: Camera, vertices: jax.Array, faces: jax.Array, face_mask: jax.Array | None = None,
                 *, tile: int = 16, table_height: float | None = 0.0):
    """Depth image of a mesh (and the table) seen by `cam`.

    Args:
      cam: Camera.
      vertices: float32 [V, 3] table frame; faces: int32 [F, 3].
      face_mask: bool [F] real faces (padded batches); default all.
      tile: static, pixels per side of each triangle's raster block.
      table_height: the table plane behind the mesh; None renders no table (FAR).
    Returns:
      (depth float32 [H, W] metres along the optical axis, mask bool [H, W] the pixels
       the mesh covers, overflow bool [] some triangle exceeded the tile).
    """
    h, w = cam.height, cam.width
    uv, z = project(cam, vertices.astype(jnp.float32))
    tri_uv = uv[faces]                     # [F, 3, 2]
    tri_z = z[faces]                       # [F, 3]
    ok = jnp.all(tri_z > 1e-3, axis=1)
    if face_mask is not None:
        ok = ok & face_mask
    lo = jnp.floor(jnp.min(tri_uv, axis=1))  # [F, 2]
    hi = jnp.ceil(jnp.max(tri_uv, axis=1))
    overflow = jnp.any(ok & jnp.any(hi - lo + 1 > tile, axis=1))
    o = jnp.arange(tile, dtype=jnp.float32)
    pu = lo[:, 0, None, None] + o[None, None, :]    # [F, 1, T]
    pv = lo[:, 1, None, None] + o[None, :, None]    # [F, T, 1]
    a, b, c = tri_uv[:, 0], tri_uv[:, 1], tri_uv[:, 2]

    def edge(p, q, x, y):  # twice the signed area of (p, q, (x, y)), [F, T, T]
        return ((q[:, 0] - p[:, 0])[:, None, None] * (y - p[:, 1, None, None])
                - (q[:, 1] - p[:, 1])[:, None, None] * (x - p[:, 0, None, None]))

    area = ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))
    area = jnp.where(jnp.abs(area) > 1e-12, area, 1e-12)[:, None, None]
    w0 = edge(b, c, pu, pv) / area
    w1 = edge(c, a, pu, pv) / area
    w2 = edge(a, b, pu, pv) / area
    inside = (w0 >= 0) & (w1 >= 0) & (w2 >= 0) & ok[:, None, None]
    inside = inside & (pu >= 0) & (pu < w) & (pv >= 0) & (pv < h)
    inv_z = (w0 / tri_z[:, 0, None, None] + w1 / tri_z[:, 1, None, None]
             + w2 / tri_z[:, 2, None, None])
    d = 1.0 / jnp.maximum(inv_z, 1e-9)
    flat = (pv * w + pu).astype(jnp.int32)
    flat = jnp.where(inside, flat, h * w)   # out of range: dropped
    mesh = jnp.full((h * w,), FAR, jnp.float32).at[flat.reshape(-1)].min(
        jnp.broadcast_to(d, flat.shape).reshape(-1), mode="drop").reshape(h, w)
    mask = mesh < FAR
    if table_height is None:
        return mesh, mask, overflow
    tab = table_depth(cam, table_height)
    return jnp.minimum(mesh, tab), mask & (mesh <= tab), overflow


def depth_noise_sigma(depth: jax.Array, sigma0: float = 0.001, k: float = 0.0019,
                      z0: float = 0.4) -> jax.Array:
    """Per-pixel depth noise (m): sigma(z) = sigma0 + k (z - z0)^2 (D435-like: ~2 mm at 1.1 m)."""
    return sigma0 + k * (depth - z0) ** 2


def add_depth_noise(key: jax.Array, depth: jax.Array, **kwargs) -> jax.Array:
    """Depth [H, W] with Gaussian noise of `depth_noise_sigma`; FAR pixels stay FAR."""
    noisy = depth + depth_noise_sigma(depth, **kwargs) * jax.random.normal(key, depth.shape)
    return jnp.where(depth < FAR, noisy, depth)


def to_uint16_mm(depth) -> np.ndarray:
    """Depth in metres to the sensor's uint16 millimetres (0 = no reading; FAR -> 0)."""
    d = np.asarray(depth, np.float64)
    mm = np.where((d > 0) & (d < 65.0), np.round(d * 1000.0), 0.0)
    return mm.astype(np.uint16)


def render_capsules(cam: Camera, p0: jax.Array, p1: jax.Array, radius: jax.Array) -> jax.Array:
    """Depth [H, W] (m, along the optical axis) of the nearest of L capsules (segments
    p0 -> p1 [L, 3], table frame, radius [L]) on every pixel ray; FAR where none is hit.

    Exact ray-capsule intersection (the cylinder's side, else the nearer end sphere),
    analytic per pixel and capsule: H * W * L tests, no tile. Used for what stands between
    the camera and the garment (the arms' links: `observe(occluders=...)`)."""
    rays = pixel_rays(cam)                                   # [H, W, 3], camera frame, z = 1
    norm = jnp.linalg.norm(rays, axis=-1)
    rd = rays / norm[..., None]                              # unit directions
    r = cam.cam_to_table[:3, :3]
    a = (p0.astype(jnp.float32) - cam.cam_to_table[:3, 3]) @ r    # camera frame [L, 3]
    b = (p1.astype(jnp.float32) - cam.cam_to_table[:3, 3]) @ r

    def one(best, cap):
        pa, pb, rad = cap
        ba = pb - pa
        oa = -pa                                             # ray origin (camera centre) - a
        baba = jnp.dot(ba, ba)
        bard = rd @ ba                                       # [H, W]
        baoa = jnp.dot(ba, oa)
        rdoa = rd @ oa
        oaoa = jnp.dot(oa, oa)
        qa = baba - bard * bard
        qb = baba * rdoa - baoa * bard
        qc = baba * oaoa - baoa * baoa - rad * rad * baba
        h = qb * qb - qa * qc
        t_side = (-qb - jnp.sqrt(jnp.maximum(h, 0.0))) / jnp.where(jnp.abs(qa) > 1e-12, qa, 1e-12)
        y = baoa + t_side * bard
        side = (h >= 0) & (jnp.abs(qa) > 1e-12) & (y > 0) & (y < baba) & (t_side > 0)
        # End spheres: the one on the side of the cylinder's hit parameter.
        oc = jnp.where((y <= 0)[..., None], oa, -pb)         # ray origin - sphere centre
        b2 = jnp.sum(rd * oc, axis=-1)
        c2 = jnp.sum(oc * oc, axis=-1) - rad * rad
        h2 = b2 * b2 - c2
        t_cap = -b2 - jnp.sqrt(jnp.maximum(h2, 0.0))
        cap_hit = (h2 >= 0) & (t_cap > 0)
        t = jnp.where(side, t_side, jnp.where(cap_hit, t_cap, jnp.inf))
        return jnp.minimum(best, t), None

    best, _ = jax.lax.scan(one, jnp.full(rd.shape[:2], jnp.inf, jnp.float32),
                           (a, b, radius.astype(jnp.float32)))
    depth = best / norm                                      # distance along the ray -> depth
    return jnp.where(jnp.isfinite(depth), depth, FAR)
