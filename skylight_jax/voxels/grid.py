"""The voxel grid spec shared by ground truth, carving, scoring and export.

A `VoxelGrid` is static metadata (frozen, hashable Python values, never arrays), so it can be
a `static_argnames` argument of jitted functions; changing it recompiles.

Frame: x east, y north, z up, metres; the pit centre is at x = y = 0 and the undisturbed
terrain around z = 0. Voxel (i, j, k) is the half-open box
``[origin + (i, j, k) * voxel_size, origin + (i + 1, j + 1, k + 1) * voxel_size)``.
Flat voxel ids are C order: ``id = (i * ny + j) * nz + k``.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np


def _finite_positive(name: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")


@dataclasses.dataclass(frozen=True)
class VoxelGrid:
    """An axis-aligned grid of cubic voxels.

    origin: (3,) float, metres, the min corner of voxel (0, 0, 0).
    voxel_size: float, metres, the edge of one voxel.
    shape: (3,) int, voxels along x, y, z.
    """

    origin: tuple[float, float, float]
    voxel_size: float
    shape: tuple[int, int, int]

    def __post_init__(self):
        origin = tuple(float(v) for v in self.origin)
        shape = tuple(int(v) for v in self.shape)
        if len(origin) != 3 or not all(math.isfinite(v) for v in origin):
            raise ValueError(f"VoxelGrid.origin must be 3 finite numbers, got {self.origin!r}")
        _finite_positive("VoxelGrid.voxel_size", self.voxel_size)
        if len(shape) != 3 or any(n < 1 for n in shape):
            raise ValueError(f"VoxelGrid.shape must be 3 integers >= 1, got {self.shape!r}")
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "voxel_size", float(self.voxel_size))

    @property
    def size(self) -> int:
        """Number of voxels."""
        return int(np.prod(self.shape))

    @property
    def lower(self) -> np.ndarray:
        """(3,) float64, metres: the min corner of the grid."""
        return np.asarray(self.origin, dtype=np.float64)

    @property
    def upper(self) -> np.ndarray:
        """(3,) float64, metres: the max corner of the grid."""
        return self.lower + np.asarray(self.shape, dtype=np.float64) * self.voxel_size

    def centers(self, axis: int) -> np.ndarray:
        """(shape[axis],) float64, metres: voxel centre coordinates along one axis."""
        return self.origin[axis] + (np.arange(self.shape[axis]) + 0.5) * self.voxel_size

    def index(self, points):
        """Integer voxel indices of points (numpy or jax arrays).

        points: (..., 3) float, metres.
        Returns (..., 3) int32 indices; points outside the grid give indices outside
        ``[0, shape)`` (check with `inside`).
        """
        xp = _array_module(points)
        rel = (points - xp.asarray(self.origin, dtype=points.dtype)) / self.voxel_size
        return xp.floor(rel).astype(xp.int32)

    def inside(self, ijk):
        """(...,) bool: whether integer indices (..., 3) lie in the grid."""
        xp = _array_module(ijk)
        shape = xp.asarray(self.shape, dtype=xp.int32)
        return xp.all((ijk >= 0) & (ijk < shape), axis=-1)

    def flat(self, ijk):
        """(...,) int32 flat C-order ids of integer indices (..., 3), or of a 3-tuple of
        index arrays (i, j, k) (no bounds check)."""
        _, ny, nz = self.shape
        i, j, k = ijk if isinstance(ijk, tuple | list) else (ijk[..., 0], ijk[..., 1],
                                                               ijk[..., 2])
        return (i * ny + j) * nz + k

    def unflat(self, ids):
        """(..., 3) int32 indices of flat ids (...,)."""
        xp = _array_module(ids)
        _, ny, nz = self.shape
        i = ids // (ny * nz)
        j = (ids // nz) % ny
        k = ids % nz
        return xp.stack([i, j, k], axis=-1).astype(xp.int32)

    def voxel_centers(self, ijk):
        """(..., 3) float, metres: centres of integer indices (..., 3)."""
        xp = _array_module(ijk)
        return xp.asarray(self.origin) + (ijk + 0.5) * self.voxel_size

    def to_dict(self) -> dict:
        return {"origin": list(self.origin), "voxel_size": self.voxel_size,
                "shape": list(self.shape)}

    @classmethod
    def from_dict(cls, d: dict) -> VoxelGrid:
        return cls(tuple(d["origin"]), float(d["voxel_size"]), tuple(d["shape"]))

    @classmethod
    def covering(cls, lower, upper, voxel_size: float) -> VoxelGrid:
        """The smallest grid of `voxel_size` voxels whose box contains [lower, upper]."""
        _finite_positive("voxel_size", voxel_size)
        lower = np.asarray(lower, dtype=np.float64)
        upper = np.asarray(upper, dtype=np.float64)
        if lower.shape != (3,) or upper.shape != (3,) or not np.all(upper > lower):
            raise ValueError(f"grid bounds must satisfy lower < upper, got {lower}, {upper}")
        shape = np.ceil((upper - lower) / voxel_size - 1e-9).astype(int)
        return cls(tuple(lower.tolist()), voxel_size, tuple(int(n) for n in shape))


def _array_module(x):
    if isinstance(x, np.ndarray | np.generic):
        return np

    return jnp
