"""Keep-out-aware rover paths: straight lines, or tangent-arc-tangent around the pit.

The rover may not enter the keep-out disk (the pit plus a ring of `keepout_width` metres
around its rim, paper section 4.4). Between two waypoints outside that disk the shortest path
is the straight segment when it misses the disk, and otherwise the classic
tangent - arc - tangent curve: a tangent from the start to the circle, an arc along the circle
(the short way round) and a tangent from the circle to the goal (paper section 4.5: "the path
skirts the skylight until it can continue in a straight line toward the target waypoint").

Two kinds of function live here:

- jittable, vmappable queries on jax / numpy arrays: `path_length`, `path_lengths_from`,
  `pairwise_path_lengths`, `segment_hits_disk`;
- host-side (numpy) builders for routes and figures: `path_polyline`, `route_polyline`,
  `route_length`, `polyline_length`, `nearest_neighbour_order`.

Frame: x east, y north, metres; only the horizontal (x, y) part of a position matters here.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "keepout_radius",
    "segment_hits_disk",
    "path_length",
    "path_lengths_from",
    "pairwise_path_lengths",
    "path_polyline",
    "route_polyline",
    "route_length",
    "polyline_length",
    "nearest_neighbour_order",
]


def keepout_radius(pit_radius: float, keepout_width: float) -> float:
    """Radius of the keep-out disk, metres: the pit rim plus the keep-out ring (section 4.4)."""
    for name, value in (("pit_radius", pit_radius), ("keepout_width", keepout_width)):
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return float(pit_radius) + float(keepout_width)


def _xp(*xs):
    """numpy for host inputs (float64 route measurements), jax.numpy otherwise (jit/vmap)."""
    if all(isinstance(x, np.ndarray | np.generic | float | int) for x in xs):
        return np
    return jnp


def _prep(xp, a, b, center, radius):
    dt = np.float64 if xp is np else jnp.float32
    a = xp.asarray(a, dt)[..., :2]
    b = xp.asarray(b, dt)[..., :2]
    c = xp.asarray(center, dt)[..., :2]
    return a, b, c, xp.asarray(radius, dt)


def _safe_norm(xp, v):
    """|v| over the last axis with a NaN-free gradient at 0."""
    sq = xp.sum(v * v, axis=-1)
    ok = sq > 0
    return xp.where(ok, xp.sqrt(xp.where(ok, sq, 1.0)), 0.0)


def _hits(xp, a, b, c, r):
    pa, ab = a - c, b - a
    ab2 = xp.sum(ab * ab, axis=-1)
    s = xp.clip(-xp.sum(pa * ab, axis=-1) / xp.where(ab2 > 0, ab2, 1.0), 0.0, 1.0)
    closest = pa + s[..., None] * ab
    # A relative tolerance so that a path that grazes the circle (the tangent segments of
    # our own detours) is not reported as crossing it.
    return _safe_norm(xp, closest) < r * (1.0 - 1e-5)


def segment_hits_disk(a, b, center, radius):
    """Whether the segment a-b passes through the open disk.

    a, b: (..., 2) float, metres; center: (2,) float, metres; radius: float, metres.
    Returns bool (...,): numpy for numpy inputs, jax otherwise. Touching the circle
    tangentially does not count.
    """
    xp = _xp(a, b, center, radius)
    return _hits(xp, *_prep(xp, a, b, center, radius))


def path_length(a, b, center, radius):
    """Length of the shortest path from a to b that stays outside the disk, metres.

    a, b: (..., 2) or (..., 3) float, metres (z ignored); center: (2,) float; radius: float,
    metres. Returns (...,) float: float64 numpy for numpy inputs (host route measurement),
    float32 jax otherwise (jittable and vmappable). Points inside the disk are treated as if
    they were on its circle (the tangent length is 0); the rover never stands there.
    """
    xp = _xp(a, b, center, radius)
    a, b, c, r = _prep(xp, a, b, center, radius)
    pa, pb = a - c, b - c
    straight = _safe_norm(xp, b - a)
    da = xp.maximum(_safe_norm(xp, pa), r)
    db = xp.maximum(_safe_norm(xp, pb), r)
    cross = pa[..., 0] * pb[..., 1] - pa[..., 1] * pb[..., 0]
    dot = xp.sum(pa * pb, axis=-1)
    theta = xp.arctan2(xp.abs(cross), dot)  # angle between the radii, in [0, pi]
    r_safe = xp.where(r > 0, r, 1.0)
    alpha_a = xp.arccos(xp.clip(r_safe / da, -1.0, 1.0))
    alpha_b = xp.arccos(xp.clip(r_safe / db, -1.0, 1.0))
    arc = xp.maximum(theta - alpha_a - alpha_b, 0.0)
    tangents = xp.sqrt(xp.maximum(da * da - r * r, 0.0)) + xp.sqrt(
        xp.maximum(db * db - r * r, 0.0)
    )
    detour = tangents + r * arc
    hits = _hits(xp, a, b, c, r) & (r > 0)
    return xp.where(hits, detour, straight)


def path_lengths_from(a, points, center, radius):
    """(n,) keep-out path lengths from one point a (2,) to points (n, 2), metres.

    numpy in, numpy out (float64); jax in (or under jit), float32 jax out.
    """
    if _xp(a, points, center, radius) is np:
        return path_length(np.asarray(a)[None], points, center, radius)
    return jax.vmap(path_length, in_axes=(None, 0, None, None))(a, points, center, radius)


def pairwise_path_lengths(points, center, radius):
    """(n, n) keep-out path lengths between all pairs of points (n, 2), metres (as above)."""
    if _xp(points, center, radius) is np:
        p = np.asarray(points)
        return path_length(p[:, None], p[None], center, radius)
    return jax.vmap(path_lengths_from, in_axes=(0, None, None, None))(
        points, points, center, radius
    )


def path_polyline(a, b, center, radius: float, arc_step_m: float = 0.5) -> np.ndarray:
    """Vertices of the keep-out path from a to b, for plotting and for driving.

    a, b: (2,) float, metres, outside the disk; center: (2,); radius: metres.
    arc_step_m: the largest polygon edge used for the arc, metres.
    Returns (k, 2) float64 vertices, a first and b last. The arc is drawn as the polygon
    circumscribed about the circle (edges tangent to it), so no part of the polyline enters
    the disk; its length exceeds the exact arc by a relative 1 - tan(d/2) / (d/2) for the
    polygon's angular step d.
    """
    if not (math.isfinite(arc_step_m) and arc_step_m > 0):
        raise ValueError(f"arc_step_m must be a finite number > 0, got {arc_step_m!r}")
    a = np.asarray(a, np.float64)[:2]
    b = np.asarray(b, np.float64)[:2]
    c = np.asarray(center, np.float64)[:2]
    r = float(radius)
    if r <= 0 or not bool(_hits(np, a, b, c, r)):
        return np.stack([a, b])
    pa, pb = a - c, b - c
    da = max(float(np.hypot(*pa)), r)
    db = max(float(np.hypot(*pb)), r)
    alpha_a, alpha_b = math.acos(r / da), math.acos(r / db)
    phi_a, phi_b = math.atan2(pa[1], pa[0]), math.atan2(pb[1], pb[0])
    # Turn the short way round: counter-clockwise when b lies to the left of c->a.
    ccw = pa[0] * pb[1] - pa[1] * pb[0] >= 0
    sign = 1.0 if ccw else -1.0
    start = phi_a + sign * alpha_a
    sweep = (phi_b - phi_a) * sign % (2 * math.pi)  # the short-way angle, in [0, 2 pi)
    if sweep > math.pi:
        sweep = 2 * math.pi - sweep
    arc = max(sweep - alpha_a - alpha_b, 0.0)
    n = max(1, math.ceil(arc * r / arc_step_m))
    step = arc / n
    verts = [a, c + r * np.array([math.cos(start), math.sin(start)])]
    if n > 0 and arc > 0:
        rv = r / math.cos(step / 2)
        for i in range(n):
            ang = start + sign * (i + 0.5) * step
            verts.append(c + rv * np.array([math.cos(ang), math.sin(ang)]))
        end = start + sign * arc
        verts.append(c + r * np.array([math.cos(end), math.sin(end)]))
    verts.append(b)
    return np.stack(verts)


def route_polyline(
    waypoints, center, radius: float, arc_step_m: float = 0.5
) -> np.ndarray:
    """(k, 2) float64 vertices of the route through waypoints (m, 2+) in order, metres."""
    wp = np.asarray(waypoints, np.float64)
    if wp.ndim != 2 or wp.shape[0] == 0:
        raise ValueError(f"waypoints must have shape (m, 2) with m >= 1, got {wp.shape}")
    wp = wp[:, :2]
    pieces = [wp[:1]]
    for a, b in zip(wp[:-1], wp[1:], strict=True):
        pieces.append(path_polyline(a, b, center, radius, arc_step_m)[1:])
    return np.concatenate(pieces)


def route_length(waypoints, center, radius: float) -> float:
    """Exact keep-out path length through waypoints (m, 2+) in order, metres."""
    wp = np.asarray(waypoints, np.float64)
    if wp.ndim != 2 or wp.shape[0] == 0:
        raise ValueError(f"waypoints must have shape (m, 2) with m >= 1, got {wp.shape}")
    if wp.shape[0] < 2:
        return 0.0
    legs = path_length(wp[:-1, :2], wp[1:, :2], np.asarray(center, np.float64),
                       np.float64(radius))
    return float(np.sum(legs))


def polyline_length(poly) -> float:
    """Sum of the segment lengths of a polyline (k, d), metres."""
    p = np.asarray(poly, np.float64)
    if p.shape[0] < 2:
        return 0.0
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))


def nearest_neighbour_order(dist: np.ndarray, start: int = 0) -> np.ndarray:
    """Greedy nearest-neighbour tour order over a distance matrix (host, numpy).

    dist: (n, n) float, metres; start: the index the tour begins at.
    Returns (n,) int64, a permutation of range(n) beginning with `start`; ties go to the
    lowest index.
    """
    d = np.asarray(dist, np.float64)
    n = d.shape[0]
    if d.shape != (n, n):
        raise ValueError(f"dist must be a square (n, n) matrix, got {d.shape}")
    if not 0 <= start < max(n, 1):
        raise ValueError(f"start must be in [0, {n}), got {start}")
    if n == 0:
        return np.zeros(0, np.int64)
    visited = np.zeros(n, bool)
    order = [start]
    visited[start] = True
    for _ in range(n - 1):
        row = np.where(visited, np.inf, d[order[-1]])
        nxt = int(np.argmin(row))
        order.append(nxt)
        visited[nxt] = True
    return np.asarray(order, np.int64)
