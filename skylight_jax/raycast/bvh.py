"""Wide bounding volume hierarchies over triangle meshes, built on the host (numpy).

`build_bvh` sorts the triangles along a Morton curve of their centroids, then builds a binary
tree top-down in which every node is a contiguous range of the sorted list, split by the
surface area heuristic (leaf-count SAH, leaves of up to `width` triangles). A large range
tries only the boundaries of Morton cells a few code bits below its common prefix (a split a
few triangles off a curve jump would drag far-away triangles into a child), a small one every
position. All ranges of a level are split together with segmented running min/max passes, so
the build is a few dozen vectorized numpy passes. The binary tree is then collapsed to
`width`-wide nodes (a node adopts the children of its largest-area inner child until it has
`width`), stored level by level; leaves sit at various depths. The older build is kept as
``method="morton"``: `width` consecutive sorted triangles per leaf, `width` consecutive nodes
per parent, all leaves at one depth (faster to build, several times more traversal steps;
docs/BENCHMARKS.md).

Node records are "unified": every node is a ``(width, 9)`` float32 block. For an inner node
row j holds child j's box (``lo (3), hi (3)``, then 3 unused floats); for a leaf row j holds
triangle j's three vertices. One gather per traversal step (`raycast`) therefore fetches
everything the step needs.
"""

from __future__ import annotations

import dataclasses
import functools
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Bvh", "LazyBvh", "as_bvh", "build_bvh", "bvh_triangles"]

# Boxes are grown by this fraction of the scene extent so that float rounding in the slab test
# never culls a box whose triangle the (exact-on-edges) triangle test would hit.
_BOX_PAD_REL = 2e-6

@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["nodes", "child", "tri_ids", "face_normals"],
    meta_fields=["width", "depth", "n_faces"],
)
@dataclasses.dataclass(frozen=True)
class Bvh:
    """A wide bounding volume hierarchy over a triangle mesh (a pytree of jax arrays).

    nodes: (n_nodes, width, 9) float32, metres. Inner node: row j = child j's box
        ``(lo_x, lo_y, lo_z, hi_x, hi_y, hi_z, 0, 0, 0)``, empty children have
        ``lo = +inf, hi = -inf``. Leaf: row j = triangle j's vertices ``(v0, v1, v2)``, padding
        triangles are all zero (degenerate, never hit). Node 0 is the root; nodes are stored
        level by level (a level may mix inner nodes and leaves), an inner node's children
        after it.
    child: (n_nodes,) int32. Inner node: index of its first child (the children are
        contiguous). Leaf: ``-1 - leaf_index``; its triangle slots are
        ``leaf_index * width + j``.
    tri_ids: (n_leaves * width,) int32, the input face index of each triangle slot, -1 for
        padding.
    face_normals: (n_faces, 3) float32, unit normals of the input faces (right-hand rule on
        the face's vertex order; zero for degenerate faces).
    width: static int, the branching factor and the triangles per leaf.
    depth: static int, the largest number of inner nodes on a root-to-leaf path (0 when the
        root is a leaf).
    n_faces: static int, the number of input faces.
    """

    nodes: jax.Array
    child: jax.Array
    tri_ids: jax.Array
    face_normals: jax.Array
    width: int
    depth: int
    n_faces: int

    @property
    def stack_size(self) -> int:
        """Traversal stack entries that can never overflow: at most ``width - 1`` pushes per
        inner level on the current path (near-first descent), plus one."""
        return self.depth * (self.width - 1) + 1

    @property
    def n_nodes(self) -> int:
        return int(self.nodes.shape[0])


def _spread_bits_21(x: np.ndarray) -> np.ndarray:
    """Insert two zero bits between each of the low 21 bits of x (uint64), for 3D Morton."""
    x = x.astype(np.uint64) & np.uint64(0x1FFFFF)
    x = (x | (x << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
    x = (x | (x << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
    x = (x | (x << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    x = (x | (x << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    x = (x | (x << np.uint64(2))) & np.uint64(0x1249249249249249)
    return x


def _morton_sort(centroids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(order, sorted codes) of points (n, 3) along a 63-bit Morton curve (uint64 codes)."""
    lo = centroids.min(axis=0)
    extent = float(np.max(centroids.max(axis=0) - lo))
    scale = (2**21 - 1) / extent if extent > 0 else 0.0
    q = np.clip(((centroids - lo) * scale).astype(np.int64), 0, 2**21 - 1)
    code = (
        (_spread_bits_21(q[:, 0]) << np.uint64(2))
        | (_spread_bits_21(q[:, 1]) << np.uint64(1))
        | _spread_bits_21(q[:, 2])
    )
    order = np.argsort(code, kind="stable")
    return order, code[order]


def _high_bit(x: np.ndarray) -> np.ndarray:
    """Index of the highest set bit of each uint64 (int64; -1 for 0), exactly."""
    y = x.astype(np.uint64)
    r = np.zeros(y.shape, np.int64)
    for sh in (32, 16, 8, 4, 2, 1):
        m = (y >> np.uint64(sh)) != 0
        r += np.where(m, sh, 0)
        y = np.where(m, y >> np.uint64(sh), y)
    return np.where(x == 0, -1, r)


def _seg_extent(lo, hi, off):
    """Extent (3, m) of the running box of each block's segment, from the segment's start.

    lo, hi: (3, m) block boxes (coordinates >= 0); off: (m,) = segment id * big, with big
    above the value range. Shifting segment s by s * big lets one running max / min over the
    whole array restart at every segment (an earlier segment's values can never win).
    Approximate (float64 rounding at the shifted magnitude): only for scoring splits.
    """
    return (np.maximum.accumulate(hi + off, axis=1) - np.minimum.accumulate(lo - off, axis=1)
            - 2.0 * off)


def _half_area(lo, hi):
    """Half surface area of boxes (..., 3)."""
    e = np.maximum(hi - lo, 0.0)
    return e[..., 0] * e[..., 1] + e[..., 1] * e[..., 2] + e[..., 2] * e[..., 0]


def _half_area_ext(e):
    """Half surface area from extents (3, m)."""
    e = np.maximum(e, 0.0)
    return e[0] * e[1] + e[1] * e[2] + e[2] * e[0]


# Binary levels after which a segment is split in the middle instead of by SAH (bounds the
# depth, hence the traversal stack, on adversarial inputs).
_SAH_MAX_LEVELS = 48
# A segment of up to _SAH_EXACT triangles tries every split position; a larger one only the
# boundaries of Morton cells up to _SAH_CELL_BITS code bits below its own common prefix
# (<= 2^_SAH_CELL_BITS candidates). Along a Z-curve, a split a few triangles off a cell
# boundary drags stray triangles from far away into a child: evenly spaced candidates (every
# m/256 triangles) cost 30 % more traversal steps in the measurements.
_SAH_EXACT = 16
_SAH_CELL_BITS = 3


def _sah_binary(tlo, thi, code, width):
    """Top-down binary SAH tree over triangles already sorted along a Morton curve.

    Every node is a contiguous range of the sorted list; a node of more than `width`
    triangles is split at the candidate position minimising
    ``area(left) * ceil(n_left / width) + area(right) * ceil(n_right / width)`` (leaf-count
    SAH: a leaf holds up to `width` triangles). Candidates: every position in small segments,
    Morton-cell boundaries in large ones (`_SAH_EXACT`). All nodes of a level are split
    together with segmented running min/max passes (vectorized numpy).

    tlo, thi: (n, 3) float64 triangle boxes in sorted order; code: (n,) uint64 sorted Morton
    codes. Returns (start, count, left, right, level) per binary node (node 0 the root;
    left = right = -1 for leaves).
    """
    n = len(tlo)
    cap = 2 * n + 1
    b_start = np.zeros(cap, np.int64)
    b_count = np.zeros(cap, np.int64)
    b_left = np.full(cap, -1, np.int64)
    b_right = np.full(cap, -1, np.int64)
    b_level = np.zeros(cap, np.int64)
    b_count[0] = n
    n_nodes = 1
    lo0 = tlo.min(axis=0)
    # (3, n + 1): one padding column so that reduceat may be given the end index n.
    LO = np.ascontiguousarray(np.concatenate([tlo - lo0, tlo[-1:] - lo0]).T)
    HI = np.ascontiguousarray(np.concatenate([thi - lo0, thi[-1:] - lo0]).T)
    big = 2.0 * float(np.max(HI)) + 1.0
    # hb[i]: highest bit in which codes i - 1 and i differ (-1: equal; hb[0] unused).
    hb = np.concatenate([[64], _high_bit(code[1:] ^ code[:-1])]).astype(np.int8)
    active = np.array([0], np.int64) if n > width else np.zeros(0, np.int64)
    level = 0
    while active.size:
        s, m = b_start[active], b_count[active]
        k = len(active)
        if level < _SAH_MAX_LEVELS:
            # Block starts: every element of a small segment, the cell boundaries of a large.
            bstart = np.zeros(0, np.int64)
            small = m <= _SAH_EXACT
            parts = []
            if small.any():
                ms = m[small]
                e0 = np.repeat(s[small] - (np.cumsum(ms) - ms), ms)
                parts.append(e0 + np.arange(int(ms.sum()), dtype=np.int64))
            if (~small).any():
                sl, ml = s[~small], m[~small]
                top = _high_bit(code[sl] ^ code[sl + ml - 1])
                thr = np.where(top < 0, -1, top - _SAH_CELL_BITS)
                e0 = np.repeat(sl - (np.cumsum(ml) - ml), ml)
                idx = e0 + np.arange(int(ml.sum()), dtype=np.int64)
                t_el = np.repeat(thr, ml)
                keep = (hb[idx] >= t_el) | (t_el < 0)
                keep[np.cumsum(ml) - ml] = True  # the segment starts
                parts.append(idx[keep])
            bstart = np.concatenate(parts) if len(parts) == 1 else np.sort(np.concatenate(parts))
            seg_of_start = np.searchsorted(s, bstart, side="right") - 1
            total = len(bstart)
            nb = np.bincount(seg_of_start, minlength=k)
            first = np.concatenate([[0], np.cumsum(nb)[:-1]])
            seg = seg_of_start
            bend = np.empty(total, np.int64)
            bend[:-1] = bstart[1:]
            last = first + nb - 1
            bend[last] = s + m
            if total == int(m.sum()):
                blo, bhi = LO[:, bstart], HI[:, bstart]
            else:
                # One reduceat index per block, plus one per gap between segments (the
                # finished ranges in between), whose results are dropped.
                ends = s + m
                gap = np.ones(k, bool)
                gap[:-1] = ends[:-1] != s[1:]
                bounds = np.concatenate([bstart, ends[gap]])
                is_block = np.concatenate([np.ones(total, bool), np.zeros(int(gap.sum()), bool)])
                o = np.argsort(bounds, kind="stable")
                bounds, is_block = bounds[o], is_block[o]
                sel = np.flatnonzero(is_block)
                blo = np.minimum.reduceat(LO, bounds, axis=1)[:, sel]
                bhi = np.maximum.reduceat(HI, bounds, axis=1)[:, sel]
            off = seg * big
            pre = _half_area_ext(_seg_extent(blo, bhi, off))
            roff = ((k - 1) - seg[::-1]) * big
            suf = _half_area_ext(_seg_extent(blo[:, ::-1], bhi[:, ::-1], roff))[::-1]
            # Split after block e: left = segment start .. end of e, right = the rest.
            n_left = bend - s[seg]
            n_right = m[seg] - n_left
            cost = np.empty(total)
            cost[:-1] = pre[:-1] * -(-n_left[:-1] // width) + suf[1:] * -(-n_right[:-1] // width)
            cost[last] = np.inf
            best = np.minimum.reduceat(cost, first)
            cand = np.flatnonzero(cost <= best[seg])
            cseg = seg[cand]
            keep = np.concatenate([[True], cseg[1:] != cseg[:-1]])
            split = n_left[cand[keep]]
            # A segment whose candidates are all inf-cost (a single block) splits in the middle.
            split = np.where(nb > 1, split, m // 2)
        else:
            split = -(-(m // 2) // width) * width
        split = np.clip(split, 1, m - 1)
        left = n_nodes + 2 * np.arange(k)
        right = left + 1
        b_left[active], b_right[active] = left, right
        b_start[left], b_count[left] = s, split
        b_start[right], b_count[right] = s + split, m - split
        b_level[n_nodes : n_nodes + 2 * k] = level + 1
        n_nodes += 2 * k
        kids = np.stack([left, right], axis=1).ravel()
        active = kids[b_count[kids] > width]
        level += 1
    sl = slice(0, n_nodes)
    return b_start[sl], b_count[sl], b_left[sl], b_right[sl], b_level[sl]


def _build_tree(tri_sorted, code, width):
    """Wide tree over Morton-sorted float32 triangles (n, 3, 3), sorted codes (n,) (host).

    Returns (levels, kids_of, start, count, left, blo, bhi): `levels[k]` the binary-node ids
    of the wide nodes of level k (level 0 = [root]), in storage order; ``kids_of[k] = (inner,
    kids)`` for the inner ones among them, `kids` (len(inner), width) their wide children's
    binary ids in range order (-1 padded; these make up level k + 1, in order); and per
    binary node its triangle range (start, count), left child (-1 for a leaf) and exact
    float64 box (blo, bhi).
    """
    vlo = tri_sorted.min(axis=1).astype(np.float64)
    vhi = tri_sorted.max(axis=1).astype(np.float64)
    start, count, left, right, level = _sah_binary(vlo, vhi, code, width)
    # Exact boxes bottom-up: leaves from their triangles, inner nodes from their children.
    n_b = len(start)
    blo = np.empty((n_b, 3))
    bhi = np.empty((n_b, 3))
    leaf = left < 0
    lid = np.flatnonzero(leaf)
    order = lid[np.argsort(start[lid])]
    bounds = np.stack([start[order], start[order] + count[order]], axis=1).ravel()
    vlo_p = np.concatenate([vlo, vlo[-1:]])
    vhi_p = np.concatenate([vhi, vhi[-1:]])
    blo[order] = np.minimum.reduceat(vlo_p, bounds, axis=0)[::2]
    bhi[order] = np.maximum.reduceat(vhi_p, bounds, axis=0)[::2]
    for lev in range(int(level.max()), -1, -1):
        ids = np.flatnonzero((level == lev) & ~leaf)
        blo[ids] = np.minimum(blo[left[ids]], blo[right[ids]])
        bhi[ids] = np.maximum(bhi[left[ids]], bhi[right[ids]])
    area = _half_area(blo, bhi)

    # Collapse to `width` children per node: open the largest-area inner child until full.
    levels = [np.array([0], np.int64)]
    kids_of = {}
    while True:
        cur = levels[-1]
        inner = cur[left[cur] >= 0]
        if not inner.size:
            break
        kids = np.full((len(inner), width), -1, np.int64)
        kids[:, 0], kids[:, 1] = left[inner], right[inner]
        rows = np.arange(len(inner))
        for slot in range(2, width):
            ok = kids >= 0
            kk = np.maximum(kids, 0)
            openable = ok & (left[kk] >= 0)
            score = np.where(openable, area[kk], -1.0)
            j = np.argmax(score, axis=1)
            go = openable[rows, j]
            victim = kids[rows, j]
            kids[go, slot] = right[victim[go]]
            kids[go, j[go]] = left[victim[go]]
        key = np.where(kids >= 0, start[np.maximum(kids, 0)], np.iinfo(np.int64).max)
        kids = np.take_along_axis(kids, np.argsort(key, axis=1, kind="stable"), axis=1)
        kids_of[len(levels) - 1] = (inner, kids)
        levels.append(kids[kids >= 0])
    return levels, kids_of, start, count, left, blo, bhi


def _check_options(width, method, where: str) -> None:
    if method not in ("sah", "morton"):
        raise ValueError(f"{where}.method must be 'sah' or 'morton', got {method!r}")
    if not isinstance(width, int) or not 2 <= width <= 16:
        raise ValueError(f"{where}.width must be an integer in [2, 16], got {width!r}")


def _checked_mesh(vertices, faces, where: str) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (n, 3) float64, faces (m, 3) int) of a valid mesh; ValueError naming `where`."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"{where}.vertices must have shape (n, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] < 1:
        raise ValueError(f"{where}.faces must have shape (n >= 1, 3), got {faces.shape}")
    if not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"{where}.faces must be integers, got dtype {faces.dtype}")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ValueError(
            f"{where}.faces must index vertices in [0, {len(vertices) - 1}], "
            f"got [{faces.min()}, {faces.max()}]"
        )
    if not np.all(np.isfinite(vertices)):
        raise ValueError(f"{where}.vertices must be finite, got NaN or inf")
    return vertices, faces


def _face_normals(tri64: np.ndarray) -> np.ndarray:
    """(n, 3) float64 unit normals of triangles (n, 3, 3) float64 (right-hand rule; zero for
    degenerate faces)."""
    # Cross product written out per component: np.cross is ~5x slower on (n, 3) rows.
    e1 = (tri64[:, 1] - tri64[:, 0]).T
    e2 = (tri64[:, 2] - tri64[:, 0]).T
    normals = np.stack(
        [
            e1[1] * e2[2] - e1[2] * e2[1],
            e1[2] * e2[0] - e1[0] * e2[2],
            e1[0] * e2[1] - e1[1] * e2[0],
        ],
        axis=1,
    )
    del e1, e2
    norm = np.sqrt(np.einsum("ij,ij->i", normals, normals))[:, None]
    return np.where(norm > 0, normals / np.where(norm > 0, norm, 1.0), 0.0)


def build_bvh(vertices, faces, *, width: int = 4, method: str = "sah") -> Bvh:
    """Build a wide BVH over a triangle mesh (host, numpy; returns jax arrays).

    vertices: (n_vertices, 3) float, metres, finite.
    faces: (n_faces, 3) int, vertex indices, n_faces >= 1.
    width: branching factor and triangles per leaf, 2 <= width <= 16 (default 4, the
        fastest measured on the CPU: docs/BENCHMARKS.md).
    method: 'sah' (default: top-down surface-area-heuristic splits of the Morton-sorted
        triangles, collapsed to `width`-wide nodes; fewer traversal steps per ray) or
        'morton' (the older bottom-up grouping of `width` consecutive Morton-sorted
        triangles / nodes, all leaves at one depth; faster to build).

    Returns a `Bvh` whose arrays live on the default device. Degenerate faces are kept (they
    are never hit) so that face indices are preserved.
    """
    _check_options(width, method, "build_bvh")
    vertices, faces = _checked_mesh(vertices, faces, "build_bvh")
    n_faces = faces.shape[0]
    tri64 = vertices[faces]  # (n_faces, 3, 3)
    tri = tri64.astype(np.float32)
    normals = _face_normals(tri64)

    order, code = _morton_sort(tri64.mean(axis=1))
    if method == "sah":
        return _build_sah(tri, order, code, normals, width, vertices)
    n_leaves = -(-n_faces // width)
    n_slots = n_leaves * width
    tri_ids = np.full(n_slots, -1, dtype=np.int32)
    tri_ids[:n_faces] = order
    leaf_tris = np.zeros((n_slots, 3, 3), dtype=np.float32)
    leaf_tris[:n_faces] = tri[order]

    # Leaf boxes from the (float32) vertices, padding slots excluded.
    pad = _BOX_PAD_REL * float(np.max(np.abs(vertices))) + 1e-6
    valid = (tri_ids >= 0)[:, None, None]
    lo = np.where(valid, leaf_tris, np.inf).min(axis=1).reshape(n_leaves, width, 3).min(axis=1)
    hi = np.where(valid, leaf_tris, -np.inf).max(axis=1).reshape(n_leaves, width, 3).max(axis=1)
    lo = lo.astype(np.float64) - pad
    hi = hi.astype(np.float64) + pad

    # Group levels bottom-up: level_boxes[k] are the boxes of the nodes on level k (from the
    # leaves up); the parents' records hold their children's boxes.
    levels = [(lo, hi)]
    while len(levels[-1][0]) > 1:
        clo, chi = levels[-1]
        n = len(clo)
        n_par = -(-n // width)
        plo = np.full((n_par * width, 3), np.inf)
        phi = np.full((n_par * width, 3), -np.inf)
        plo[:n], phi[:n] = clo, chi
        levels.append(
            (plo.reshape(n_par, width, 3).min(axis=1), phi.reshape(n_par, width, 3).max(axis=1))
        )
    depth = len(levels) - 1
    # Top-down level sizes and offsets (root first).
    sizes = [len(levels[depth - k][0]) for k in range(depth + 1)]
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    n_nodes = int(offsets[-1])

    nodes = np.zeros((n_nodes, width, 9), dtype=np.float32)
    child = np.zeros(n_nodes, dtype=np.int32)
    for k in range(depth):  # inner levels, top-down
        n = sizes[k]
        clo, chi = levels[depth - k - 1]
        nc = len(clo)
        rec_lo = np.full((n * width, 3), np.inf)
        rec_hi = np.full((n * width, 3), -np.inf)
        rec_lo[:nc], rec_hi[:nc] = clo, chi
        block = nodes[offsets[k] : offsets[k + 1]]
        # Round outward so the float32 box still contains the float64 one.
        block[:, :, 0:3] = np.nextafter(rec_lo.astype(np.float32), np.float32(-np.inf)).reshape(
            n, width, 3
        )
        block[:, :, 3:6] = np.nextafter(rec_hi.astype(np.float32), np.float32(np.inf)).reshape(
            n, width, 3
        )
        child[offsets[k] : offsets[k + 1]] = offsets[k + 1] + np.arange(n) * width
    nodes[offsets[depth] :] = leaf_tris.reshape(n_leaves, width, 9)
    child[offsets[depth] :] = -1 - np.arange(n_leaves)

    return Bvh(
        nodes=jnp.asarray(nodes),
        child=jnp.asarray(child),
        tri_ids=jnp.asarray(tri_ids),
        face_normals=jnp.asarray(normals.astype(np.float32)),
        width=width,
        depth=depth,
        n_faces=n_faces,
    )


def _build_sah(tri, order, code, normals, width, vertices) -> Bvh:
    """The wide BVH records of `_build_tree` (see `build_bvh`)."""
    n_faces = len(tri)
    levels, kids_of, start, count, left, blo, bhi = _build_tree(
        tri[order], code, width
    )
    sizes = [len(lv) for lv in levels]
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    n_nodes = int(offsets[-1])
    all_b = np.concatenate(levels)  # binary id of each wide node, in storage order
    is_leaf = left[all_b] < 0
    leaf_nodes = np.flatnonzero(is_leaf)
    n_leaves = len(leaf_nodes)
    child = np.zeros(n_nodes, dtype=np.int64)
    child[leaf_nodes] = -1 - np.arange(n_leaves)

    # Leaves: triangle slots leaf_index * width + j.
    lb = all_b[leaf_nodes]
    cnt = count[lb]
    rep = np.repeat(np.arange(n_leaves), cnt)
    j = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    slots = rep * width + j
    src = start[lb][rep] + j
    tri_ids = np.full(n_leaves * width, -1, dtype=np.int32)
    tri_ids[slots] = order[src]
    leaf_tris = np.zeros((n_leaves * width, 9), dtype=np.float32)
    leaf_tris[slots] = tri[order[src]].reshape(-1, 9)

    nodes = np.zeros((n_nodes, width, 9), dtype=np.float32)
    nodes[leaf_nodes] = leaf_tris.reshape(n_leaves, width, 9)
    pad = _BOX_PAD_REL * float(np.max(np.abs(vertices))) + 1e-6
    for k, (_, kids) in kids_of.items():
        # Wide nodes of level k that are inner, in level order; their kids go to level k + 1.
        pos_in_level = np.flatnonzero(left[levels[k]] >= 0)
        nk = (kids >= 0).sum(axis=1)
        first = offsets[k + 1] + np.concatenate([[0], np.cumsum(nk)[:-1]])
        rows = offsets[k] + pos_in_level
        child[rows] = first
        kk = np.maximum(kids, 0)
        valid = (kids >= 0)[..., None]
        rec_lo = np.where(valid, blo[kk] - pad, np.inf)
        rec_hi = np.where(valid, bhi[kk] + pad, -np.inf)
        nodes[rows, :, 0:3] = np.nextafter(rec_lo.astype(np.float32), np.float32(-np.inf))
        nodes[rows, :, 3:6] = np.nextafter(rec_hi.astype(np.float32), np.float32(np.inf))
    depth = len(kids_of)
    return Bvh(
        nodes=jnp.asarray(nodes),
        child=jnp.asarray(child.astype(np.int32)),
        tri_ids=jnp.asarray(tri_ids),
        face_normals=jnp.asarray(normals.astype(np.float32)),
        width=width,
        depth=depth,
        n_faces=n_faces,
    )


def bvh_triangles(bvh: Bvh) -> np.ndarray:
    """(n_faces, 3, 3) float32, metres: the triangles of the input faces, in input order (host).

    Read back from the BVH's leaves, so it is exactly what the kernel intersects.
    """
    w = bvh.width
    child = np.asarray(bvh.child)
    leaf_nodes = np.flatnonzero(child < 0)
    leaves = np.zeros((len(bvh.tri_ids) // w, w, 9), dtype=np.float32)
    leaves[-1 - child[leaf_nodes]] = np.asarray(bvh.nodes)[leaf_nodes]
    leaves = leaves.reshape(-1, 3, 3)
    ids = np.asarray(bvh.tri_ids)
    out = np.zeros((bvh.n_faces, 3, 3), dtype=np.float32)
    keep = ids >= 0
    out[ids[keep]] = leaves[keep]
    return out


class LazyBvh:
    """A triangle mesh whose `Bvh` is built on first use (host).

    Embree (`embree.scene`) needs only the mesh's triangles, so a run whose casts all go
    through Embree never pays for the BVH build (seconds for millions of triangles); the
    first cast with the JAX kernel (`caster.cast_rays`, `as_bvh`) builds it, once. Not a
    pytree: inside jitted code pass `get()` (a `Bvh`) or `caster.embree_scene(...)`.

    vertices, faces, width, method: as `build_bvh` (checked here, so a bad mesh fails at
    once, not at the first JAX cast).
    n_faces: int. face_normals: (n_faces, 3) float32 jax array, the built BVH's (computed
    without building it). built: whether the BVH was built. build_s: seconds the build took
    (0.0 while not built).
    """

    def __init__(self, vertices, faces, *, width: int = 4, method: str = "sah"):
        _check_options(width, method, "LazyBvh")
        self._vertices, self._faces = _checked_mesh(vertices, faces, "LazyBvh")
        self._options = {"width": width, "method": method}
        self._bvh: Bvh | None = None
        self._normals = None
        self._lock = threading.Lock()
        self.build_s = 0.0

    @property
    def n_faces(self) -> int:
        return int(self._faces.shape[0])

    @property
    def built(self) -> bool:
        return self._bvh is not None

    def triangles(self) -> np.ndarray:
        """(n_faces, 3, 3) float32, metres, in input order: what the BVH's leaves hold
        (equal to `bvh_triangles` of the built BVH), without building it."""
        return self._vertices[self._faces].astype(np.float32)

    @property
    def face_normals(self) -> jax.Array:
        if self._bvh is not None:
            return self._bvh.face_normals
        if self._normals is None:
            tri64 = self._vertices[self._faces]
            self._normals = jnp.asarray(_face_normals(tri64).astype(np.float32))
        return self._normals

    def get(self) -> Bvh:
        """The `Bvh` (`build_bvh` on the first call, then the same one)."""
        with self._lock:
            if self._bvh is None:
                t0 = time.perf_counter()
                self._bvh = build_bvh(self._vertices, self._faces, **self._options)
                self.build_s = time.perf_counter() - t0
                self._normals = None
        return self._bvh


def as_bvh(target) -> Bvh:
    """The `Bvh` of `target`: a `Bvh` itself, or a `LazyBvh`'s (built on its first use)."""
    if isinstance(target, LazyBvh):
        return target.get()
    if not isinstance(target, Bvh):
        raise ValueError(f"expected a Bvh (build_bvh) or a LazyBvh, got {type(target).__name__}")
    return target
