"""Camera images for figures: Lambertian shading with hard shadows (paper Fig. 5 style).

One primary ray per pixel (the `sensors.ray_directions` bundle of the camera), then one shadow
ray from each lit hit toward the sun. The sky and fully shadowed surfaces are black, as on the
airless Moon, unless an ambient term is asked for. Either ray-casting backend gives the same
image. The sun is a vector; `illumination.sun_direction` makes it from an azimuth (clockwise
from north) and an elevation, the package's one convention.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from skylight_jax.core import runtime
from skylight_jax.raycast import caster
from skylight_jax.raycast.bvh import Bvh, LazyBvh
from skylight_jax.sensing import sensors

__all__ = ["render"]


@runtime.jit
def _shade(normals, directions, hits_t, triangle, points, sun):
    """Lambert term and shadow-ray origins for the primary hits (n,)."""
    hit = triangle >= 0
    n = normals[jnp.maximum(triangle, 0)]
    # Face the camera: shade the side the ray sees, whatever the winding.
    n = jnp.where(jnp.sum(n * directions, axis=-1, keepdims=True) > 0, -n, n)
    lambert = jnp.where(hit, jnp.maximum(jnp.sum(n * sun, axis=-1), 0.0), 0.0)
    # Step off the surface along the normal so the shadow ray does not hit its own triangle.
    eps = 1e-3 + 1e-6 * jnp.max(jnp.abs(points), axis=-1, keepdims=True)
    origins = points + eps * n
    lit = lambert > 0
    shadow_dirs = jnp.where(lit[:, None], sun[None, :], 0.0)  # zero direction: no cast (a miss)
    return lambert, origins, shadow_dirs


def render(
    bvh: Bvh | LazyBvh,
    pose: sensors.Pose,
    spec: sensors.CameraSpec,
    sun_dir,
    *,
    normals=None,
    resolution: int | tuple[int, int] | None = None,
    ambient: float = 0.0,
    backend: str = "auto",
) -> np.ndarray:
    """A Lambertian image with hard shadows, (rows, cols) float32 in [0, 1].

    bvh: `Bvh` (or `LazyBvh`) of the scene. pose: one `sensors.Pose`. spec: a `CameraSpec` (or
    `LidarSpec`). sun_dir: (3,) vector toward the sun (normalized here;
    `illumination.sun_direction`).
    normals: optional (n_faces, 3) per-face normals (default: the BVH's face normals).
    resolution: overrides spec.resolution for quick figures (same field of view).
    ambient: brightness in [0, 1) of shadowed surfaces (0: black shadows, as on the Moon).
    backend: 'jax' | 'embree' | 'warp' | 'auto', as `caster.cast_rays`.
    Pixel value = ambient + (1 - ambient) * max(0, n . s) where lit, ambient in shadow, 0 for
    sky.
    """
    if not isinstance(spec, sensors.CameraSpec):
        raise ValueError(f"render.spec must be a CameraSpec, got {type(spec).__name__}")
    if resolution is not None:
        spec = sensors.CameraSpec(fov_deg=spec.fov_deg, resolution=resolution)
    if not (isinstance(ambient, int | float) and 0 <= ambient < 1):
        raise ValueError(f"render.ambient must be in [0, 1), got {ambient!r}")
    sun = np.asarray(sun_dir, dtype=np.float64)
    if sun.shape != (3,) or not np.all(np.isfinite(sun)) or np.linalg.norm(sun) == 0:
        raise ValueError(f"render.sun_dir must be a finite non-zero (3,) vector, got {sun_dir!r}")
    sun = jnp.asarray(sun / np.linalg.norm(sun), jnp.float32)
    if normals is None:
        normals = bvh.face_normals
    normals = jnp.asarray(normals, jnp.float32)
    if normals.shape != (bvh.n_faces, 3):
        raise ValueError(
            f"render.normals must have shape ({bvh.n_faces}, 3), got {tuple(normals.shape)}"
        )
    if np.shape(pose.position) != (3,):
        raise ValueError(
            f"render.pose must be one pose (position (3,)), got {np.shape(pose.position)}"
        )

    d = sensors.ray_directions(pose, spec)
    o = jnp.broadcast_to(jnp.asarray(pose.position, jnp.float32), d.shape)
    hits = caster.cast_rays(bvh, o, d, backend=backend)
    lambert, s_origins, s_dirs = runtime.call(_shade, normals, d, hits.t, hits.triangle,
                                              hits.point, sun)
    shadow = caster.cast_rays(bvh, s_origins, s_dirs, backend=backend)
    lit = (lambert > 0) & (shadow.triangle < 0)
    hit = hits.triangle >= 0
    value = jnp.where(hit, ambient + (1.0 - ambient) * jnp.where(lit, lambert, 0.0), 0.0)
    return np.clip(np.asarray(value, np.float32), 0.0, 1.0).reshape(spec.shape)
