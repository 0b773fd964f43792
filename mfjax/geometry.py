"""Point-cloud geometry shared by the models and the controller.

Everything here works on one cloud (batch outside with `vmap`) and is jit-friendly:
brute-force pairwise distances (N = 2048 points give a 4M-entry matrix, cheap next to
the networks), `lax.top_k` for neighbours, closed-form 3×3 eigen-decomposition through
`jnp.linalg.eigh` for normals.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def pairwise_sq_dists(a: jax.Array, b: jax.Array) -> jax.Array:
    """Squared Euclidean distances.

    Args:
        a: float [M, D].
        b: float [N, D].

    Returns:
        float [M, N], clipped at 0 (the expanded form can go slightly negative).
    """
    # Difference form, not |a|²+|b|²-2ab: it is exact for the small clouds we use and
    # keeps neighbour ties identical to a NumPy reference.
    diff = a[:, None, :] - b[None, :, :]
    return jnp.sum(diff * diff, axis=-1)


def pairwise_sq_dists_fast(a: jax.Array, b: jax.Array) -> jax.Array:
    """Squared distances through |a|² + |b|² - 2 a·b (one matmul; float32 error ~1e-7 of
    |a|², fine for neighbour search on normalised clouds), clipped at 0.

    Args:
        a: float [M, D].
        b: float [N, D].

    Returns:
        float [M, N].
    """
    sa = jnp.sum(a * a, axis=-1)
    sb = jnp.sum(b * b, axis=-1)
    return jnp.maximum(sa[:, None] + sb[None, :] - 2.0 * (a @ b.T), 0.0)


def top_k(x: jax.Array, k: int) -> tuple[jax.Array, jax.Array]:
    """`lax.top_k` over the last axis, kept a TopK on the CPU.

    XLA's CPU pipeline rewrites a TopK whose outputs are later sliced into a full sort
    of the row (measured: 512 x 2048, k = 32 goes from ~6 ms to ~200 ms); an
    optimization barrier on the outputs prevents the rewrite.

    Returns:
        (values [..., k] descending, indices int32 [..., k]; ties: lower index first).
    """
    vals, idx = jax.lax.top_k(x, k)
    return jax.lax.optimization_barrier((vals, idx.astype(jnp.int32)))


def knn(points: jax.Array, queries: jax.Array, k: int) -> tuple[jax.Array, jax.Array]:
    """The k nearest `points` of each query (brute force).

    Args:
        points: float [N, 3].
        queries: float [M, 3].
        k: static number of neighbours, 1 <= k <= N.

    Returns:
        (indices int32 [M, k], squared distances float [M, k]), nearest first. A query that
        is itself one of `points` gets itself as its first neighbour.
    """
    n = points.shape[0]
    if not 1 <= k <= n:
        raise ValueError(f"knn: k must be in [1, {n}] (number of points), got {k}")
    d2 = pairwise_sq_dists_fast(queries, points)
    neg, idx = top_k(-d2, k)
    return idx, -neg


def ball_knn(points: jax.Array, centers: jax.Array, radius: float, k: int) -> jax.Array:
    """The k nearest points of each centre that lie within `radius`; slots beyond the
    ball repeat the nearest point (a PointNet++ ball query by distance rank instead of
    index order: the same neighbourhood when the ball holds <= k points, the k closest
    otherwise).

    Args:
        points: float [N, 3].
        centers: float [S, 3].
        radius: ball radius (inside when distance < radius).
        k: static, 1 <= k <= N.

    Returns:
        int32 [S, k] indices into `points`.
    """
    idx, d2 = knn(points, centers, k)
    return jnp.where(d2 < radius * radius, idx, idx[:, :1])


def normalize_cloud(points: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Centre a cloud on its centroid and divide by its largest radius (MetaFold's rule).

    Args:
        points: float [N, 3].

    Returns:
        (normalized float [N, 3], centre float [3], scale float []) with
        `points = normalized * scale + centre`.
    """
    centre = jnp.mean(points, axis=0)
    rel = points - centre
    scale = jnp.sqrt(jnp.max(jnp.sum(rel * rel, axis=-1)))
    scale = jnp.maximum(scale, 1e-6)
    return rel / scale, centre, scale


def estimate_normals(points: jax.Array, k: int = 16) -> jax.Array:
    """Unit normals by PCA of each point's k-neighbourhood, oriented upward (n_z >= 0).

    The normal is the eigenvector of the neighbourhood covariance with the smallest
    eigenvalue. Its sign is chosen so that it points up (+z), the consistent orientation
    for a garment lying on a table; for a (near) vertical patch, where n_z is ~0, the sign
    falls back to +x, then +y, so the result is deterministic.

    Args:
        points: float [N, 3].
        k: static neighbourhood size (including the point itself), 3 <= k <= N.

    Returns:
        float [N, 3] unit normals.
    """
    if k < 3:
        raise ValueError(f"estimate_normals: k must be >= 3, got {k}")
    idx, _ = knn(points, points, k)
    nbrs = points[idx]  # [N, k, 3]
    centred = nbrs - jnp.mean(nbrs, axis=1, keepdims=True)
    cov = jnp.einsum("nki,nkj->nij", centred, centred) / k
    _, vecs = jnp.linalg.eigh(cov)  # ascending eigenvalues
    normal = vecs[:, :, 0]
    return orient_up(normal)


def orient_up(normals: jax.Array, eps: float = 1e-3) -> jax.Array:
    """Flip unit vectors so that z >= 0 (ties broken by x, then y).

    Args:
        normals: float [N, 3].
        eps: |component| below which the next axis decides the sign.

    Returns:
        float [N, 3].
    """
    x, y, z = normals[:, 0], normals[:, 1], normals[:, 2]
    sign = jnp.where(
            jnp.abs(z) > eps, jnp.sign(z),
            jnp.where(jnp.abs(x) > eps, jnp.sign(x), jnp.where(y < 0, -1.0, 1.0)))
    return normals * sign[:, None]


def safe_normalize(v: jax.Array, eps: float = 1e-8) -> jax.Array:
    """v / |v| along the last axis, with a gradient-safe norm (0 maps to 0).

    Args:
        v: float [..., D].

    Returns:
        float [..., D].
    """
    sq = jnp.sum(v * v, axis=-1, keepdims=True)
    safe_sq = jnp.where(sq > eps * eps, sq, 1.0)
    return jnp.where(sq > eps * eps, v / jnp.sqrt(safe_sq), 0.0)


def stack_height(points: jax.Array, xy: jax.Array, radius: float) -> jax.Array:
    """Highest z among `points` [N, 3] within horizontal distance `radius` of `xy` [2]:
    the top of the cloth stack there (the table, 0, where there is none)."""
    d2 = jnp.sum((points[:, :2] - xy) ** 2, axis=-1)
    return jnp.max(jnp.where(d2 < radius**2, points[:, 2], 0.0))


def searchsorted(sorted_values: jax.Array, queries: jax.Array, side: str = "left") -> jax.Array:
    """`jnp.searchsorted` with its binary search unrolled on accelerators.

    The default method is a `lax` loop of log2(N) trips, and on a GPU every trip ends
    with the loop condition copied to the host: in an H100 profile of the simulator
    (session 26) the neighbour-list build's two searches were about 1,300 of the 2,850
    host syncs of a 20-frame rollout. "scan_unrolled" is the same search (the same
    indices) as straight-line code; the CPU keeps the loop (no wait there, and shorter
    compilation)."""
    method = "scan_unrolled" if sequential_unroll() > 1 else "scan"
    return jnp.searchsorted(sorted_values, queries, side=side, method=method)


def sequential_unroll() -> int:
    """`unroll` for the long sequential `fori_loop`s (farthest point sampling): 1 on the
    CPU, 16 on accelerators; above 1 it also picks the accelerators' unrolled searches
    (`searchsorted`) and the greedy grouping's parallel sweeps. On a GPU each loop iteration ends with a
    device-to-host copy of the loop condition: an H100 profile of the 160-sample contact
    ensemble (session 25) showed 775 such copies per call, about 6600 kernel launches for
    8.6 ms of device time; unrolled 16 times, a loop of n steps syncs about n / 16 times.
    The CPU has no such wait, and unrolling there only lengthens compilation."""
    return 1 if jax.default_backend() == "cpu" else 16
