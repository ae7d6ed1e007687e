"""Host-side scenes of the optional ray casters (Embree, Warp), named by static tokens.

A host backend's scene (an Embree scene, Warp meshes) cannot be a pytree leaf, so jitted code
carries a small static handle with an integer token, and this registry maps the token to the
host object. An entry lives as long as the BVH (its node array) or the `LazyBvh` it was made
from, and is made once per such anchor: `HostScenes.find` returns the token of an existing
entry, `add` registers a new one and releases it with its anchor.
"""

from __future__ import annotations

import itertools
import threading
import weakref

import numpy as np

from skylight_jax.raycast.bvh import Bvh, LazyBvh, bvh_triangles

__all__ = ["HostScenes", "anchor_of", "mesh_triangles"]


def anchor_of(bvh: Bvh | LazyBvh):
    """What a host scene of `bvh` lives as long as: the BVH's node array, or the lazy holder."""
    return bvh if isinstance(bvh, LazyBvh) else bvh.nodes


def mesh_triangles(bvh: Bvh | LazyBvh) -> np.ndarray:
    """(n_faces, 3, 3) float32 triangles in input order, without building a lazy BVH (the
    triangles the JAX kernel tests, so every backend casts against the same mesh)."""
    return bvh.triangles() if isinstance(bvh, LazyBvh) else bvh_triangles(bvh)


class HostScenes:
    """token -> host object, each entry released when its anchor is garbage-collected.

    what: the backend's name, for the error raised on a released token.
    """

    def __init__(self, what: str):
        self._what = what
        self._items: dict[int, object] = {}
        self._by_anchor: dict[int, tuple] = {}  # id(anchor) -> (weakref to it, token)
        self._tokens = itertools.count(1)
        self._lock = threading.Lock()

    def find(self, anchor) -> int | None:
        """The token of the live entry made from `anchor`, or None."""
        with self._lock:
            entry = self._by_anchor.get(id(anchor))
            if entry is not None and entry[0]() is anchor and entry[1] in self._items:
                return entry[1]
        return None

    def add(self, anchor, item) -> int:
        """Register `item` for `anchor` (replacing an older entry of it) -> its token."""
        key = id(anchor)
        with self._lock:
            token = next(self._tokens)
            self._items[token] = item
            self._by_anchor[key] = (weakref.ref(anchor), token)
        weakref.finalize(anchor, self._release, key, token)
        return token

    def get(self, token: int):
        """The host object of `token`; ValueError once its anchor was released."""
        item = self._items.get(token)
        if item is None:
            raise ValueError(f"this {self._what} scene was released with its BVH; make it "
                             f"again from the BVH")
        return item

    def _release(self, key: int, token: int) -> None:
        with self._lock:
            self._items.pop(token, None)
            entry = self._by_anchor.get(key)
            if entry is not None and entry[1] == token:
                del self._by_anchor[key]
