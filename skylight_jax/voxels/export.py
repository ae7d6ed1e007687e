"""Export voxel models: .npz with the grid spec, PLY point clouds, OctoMap .bt files.

Host-side (numpy) only. Every writer is atomic: it writes a temporary file in the target's
directory and `os.replace`s it onto the target, so a reader never sees a half-written file and
an interrupted run leaves the previous file intact.

Model arrays are ``(nx, ny, nz)`` uint8 voxel states (`voxels.UNSEEN`, `EMPTY`, `OCCUPIED`) on a
`VoxelGrid`; positions written out are voxel centres in metres (x east, y north, z up).
"""

from __future__ import annotations

import json
import os

import numpy as np

from skylight_jax.core import files
from skylight_jax.voxels.grid import VoxelGrid
from skylight_jax.voxels.traversal import EMPTY, OCCUPIED

__all__ = ["save_model_npz", "load_model_npz", "save_ply", "load_ply_points",
           "save_octomap_bt", "occupied_centers"]

_FORMAT = "skylight_jax.voxel_model/1"


def _check_model(model, grid: VoxelGrid) -> np.ndarray:
    if not isinstance(grid, VoxelGrid):
        raise ValueError(f"grid must be a VoxelGrid, got {type(grid).__name__}")
    m = np.asarray(model)
    if m.shape != grid.shape:
        raise ValueError(f"model must have the grid shape {grid.shape}, got {m.shape}")
    if m.dtype != np.uint8:
        if not np.issubdtype(m.dtype, np.integer) or m.min(initial=0) < 0 or \
                m.max(initial=0) > OCCUPIED:
            raise ValueError(f"model must hold voxel states 0..{OCCUPIED} (uint8), got dtype "
                             f"{m.dtype}")
        m = m.astype(np.uint8)
    elif m.max(initial=0) > OCCUPIED:
        raise ValueError(f"model must hold voxel states 0..{OCCUPIED}, got max {m.max()}")
    return m


def occupied_centers(model, grid: VoxelGrid) -> np.ndarray:
    """(k, 3) float64, metres: centres of the OCCUPIED voxels, in C (flat id) order."""
    m = _check_model(model, grid)
    return grid.voxel_centers(np.argwhere(m == OCCUPIED).astype(np.float64))


def save_model_npz(path, model, grid: VoxelGrid, **meta) -> None:
    """Save a model with its grid spec (and JSON-serializable `meta`) as a compressed .npz.

    path: file path (written atomically). model: (nx, ny, nz) uint8 states.
    meta: extra keyword values stored as JSON (e.g. ``source="lander", coverage=0.46``).
    """
    m = _check_model(model, grid)
    try:
        meta_json = json.dumps(meta, sort_keys=True)
    except TypeError as err:
        raise ValueError(f"meta must be JSON-serializable: {err}") from None
    header = json.dumps({"format": _FORMAT, "grid": grid.to_dict()})
    with files.atomic_path(path, ".npz") as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, model=m, header=np.array(header), meta=np.array(meta_json))


def load_model_npz(path) -> tuple[np.ndarray, VoxelGrid, dict]:
    """Load a model saved by `save_model_npz`: returns (model uint8, grid, meta dict)."""
    with np.load(os.fspath(path), allow_pickle=False) as z:
        if "header" not in z or "model" not in z:
            raise ValueError(f"{path} is not a skylight_jax voxel model (.npz without header)")
        header = json.loads(str(z["header"]))
        if header.get("format") != _FORMAT:
            raise ValueError(f"{path}: unknown model format {header.get('format')!r}, "
                             f"expected {_FORMAT!r}")
        grid = VoxelGrid.from_dict(header["grid"])
        model = np.asarray(z["model"])
        meta = json.loads(str(z["meta"])) if "meta" in z else {}
    return _check_model(model, grid), grid, meta


def save_ply(path, model, grid: VoxelGrid, *, binary: bool = True) -> int:
    """Write the OCCUPIED voxel centres as a PLY point cloud (readable by trimesh.load).

    binary: little-endian binary PLY (default) or ASCII. Coordinates are float32 metres.
    Returns the number of points written.
    """
    pts = occupied_centers(model, grid).astype("<f4")
    n = len(pts)
    fmt = "binary_little_endian" if binary else "ascii"
    header = (f"ply\nformat {fmt} 1.0\ncomment skylight_jax occupied voxel centres, "
              f"voxel_size {grid.voxel_size} m\nelement vertex {n}\nproperty float x\n"
              f"property float y\nproperty float z\nend_header\n")
    with files.atomic_path(path, ".ply") as tmp, open(tmp, "wb") as f:
        f.write(header.encode("ascii"))
        if binary:
            f.write(pts.tobytes())
        else:
            np.savetxt(f, pts, fmt="%.6g")
    return n


def load_ply_points(path) -> np.ndarray:
    """(n, 3) float32 vertices of a PLY written by `save_ply` (binary or ASCII; a small
    reader for exactly that layout, so tests need no PLY library)."""
    with open(os.fspath(path), "rb") as f:
        lines = []
        while True:
            line = f.readline()
            if not line:
                raise ValueError(f"{path}: PLY header without end_header")
            lines.append(line.decode("ascii").strip())
            if lines[-1] == "end_header":
                break
        fmt = next(ln.split()[1] for ln in lines if ln.startswith("format"))
        n = int(next(ln.split()[2] for ln in lines if ln.startswith("element vertex")))
        if fmt == "binary_little_endian":
            data = np.frombuffer(f.read(12 * n), dtype="<f4").reshape(n, 3)
        elif fmt == "ascii":
            data = np.loadtxt(f, dtype=np.float32, ndmin=2).reshape(n, 3)
        else:
            raise ValueError(f"{path}: unsupported PLY format {fmt!r}")
    return np.array(data, dtype=np.float32)


def save_octomap_bt(path, model, grid: VoxelGrid, *, include_free: bool = True) -> int:
    """Write the model as an OctoMap binary .bt file (for octovis and OctoMap users).

    OCCUPIED voxels are set occupied and, with `include_free`, EMPTY voxels free
    (``updateNode(point, occupied)`` at voxel centres); UNSEEN voxels stay unknown. The tree's
    resolution is the grid's voxel size. Note that OctoMap aligns its voxels to multiples of
    the resolution around the world origin; a grid whose origin is not on that lattice is
    written at the nearest OctoMap voxels.

    Returns the number of voxels written. Raises ImportError with an install hint when
    octomap-python is missing.
    """
    try:
        import octomap
    except ImportError as err:
        raise ImportError("save_octomap_bt needs octomap-python: pip install octomap-python "
                          "(the 'dev' extra of skylight_jax)") from err
    m = _check_model(model, grid)
    tree = octomap.OcTree(grid.voxel_size)
    written = 0
    states = ((OCCUPIED, True), (EMPTY, False)) if include_free else ((OCCUPIED, True),)
    for state, occupied in states:
        centres = grid.voxel_centers(np.argwhere(m == state).astype(np.float64))
        if len(centres):
            tree.updateNodes(np.ascontiguousarray(centres, dtype=np.float64), occupied,
                             lazy_eval=True)
            written += len(centres)
    tree.updateInnerOccupancy()
    with files.atomic_path(path, ".bt") as tmp:
        if not tree.writeBinary(tmp.encode()):
            raise OSError(f"octomap failed to write {path}")
    return written
