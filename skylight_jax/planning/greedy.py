"""Greedy next-best-view selection (paper section 3.3): the position maximising unseen
voxels / distance, as one jitted `lax.while_loop` with a static step budget.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from skylight_jax.core import runtime
from skylight_jax.terrain import paths

__all__ = ["GreedyResult", "greedy_select"]


class GreedyResult(NamedTuple):
    """Output of `greedy_select`; arrays have the static `max_steps` length, padded.

    chosen: (S,) int32 position index per step, -1 after the last step.
    gain: (S,) int32 unseen voxels the step's position newly sees.
    metric: (S,) float32 gain / max(distance, min_distance_m).
    distance: (S,) float32 metres from the previous position (the start for step 0).
    view_gain: (S, V) int32 newly seen voxels per view, attributing each voxel to the
        lowest view of the position that sees it.
    n_steps: int32 scalar; overflow: bool, the budget ran out with gain left.
    marked: (n_voxels,) bool, the voxels predicted seen after the last step.
    """

    chosen: jax.Array
    gain: jax.Array
    metric: jax.Array
    distance: jax.Array
    view_gain: jax.Array
    n_steps: jax.Array
    overflow: jax.Array
    marked: jax.Array


@functools.partial(runtime.jit, static_argnames=("n_voxels", "n_views", "max_steps", "keepout"))
def greedy_select(ids, view_of, positions, start, center, radius, min_gain, min_distance,
                  dist_rows=None, *, n_voxels: int, n_views: int, max_steps: int,
                  keepout: bool = False):
    """Greedy next-best-view selection over padded per-position voxel ids.

    ids: (P, K) int32 distinct flat voxel ids per position (-1 = padding), ids < n_voxels.
    view_of: (P, K) int32 view index of each id (-1 for padding).
    positions: (P, 2+) float, metres; start: (2+,) float, metres, the rover's position.
    center (2,), radius: the keep-out disk, used when `keepout` (else straight distances).
    min_gain: int, stop when no position newly sees this many voxels.
    min_distance: float, metres, the distance floor of the metric.
    dist_rows: optional (P + 1, P) float distances, metres: row 0 from the start, row i + 1
        from position i (e.g. geodesics on a hazard map, `geodesic.distance_matrix`); used
        instead of straight / keep-out distances when given. +inf: unreachable (never chosen).
    Returns a `GreedyResult`.
    """
    p, _ = ids.shape
    pos = jnp.asarray(positions, jnp.float32)[:, :2]
    safe = jnp.where(ids >= 0, ids, n_voxels)  # padding points at an always-marked slot
    vsafe = jnp.where(view_of >= 0, view_of, 0)
    marked0 = jnp.zeros(n_voxels + 1, bool).at[n_voxels].set(True)

    def gains(marked):
        return jnp.sum(~marked[safe], axis=1, dtype=jnp.int32)

    def dists(cur, row):
        if dist_rows is not None:
            return jnp.asarray(dist_rows, jnp.float32)[row]
        if keepout:
            return paths.path_lengths_from(cur, pos, center, radius)
        return jnp.linalg.norm(pos - cur, axis=1)

    def cond(state):
        step, _, _, _, done, _ = state
        return (step < max_steps) & ~done

    def body(state):
        step, marked, cur, row, _, rec = state
        g = gains(marked)
        d = dists(cur, row)
        metric = g / jnp.maximum(d, min_distance)
        metric = jnp.where((g >= min_gain) & jnp.isfinite(d), metric, -jnp.inf)
        best = jnp.argmax(metric)
        ok = (g[best] >= min_gain) & jnp.isfinite(metric[best])
        new = ~marked[safe[best]]
        view_gain = jnp.zeros(n_views, jnp.int32).at[vsafe[best]].add(new.astype(jnp.int32))
        marked = marked.at[safe[best]].set(marked[safe[best]] | ok)
        rec = (
            rec[0].at[step].set(jnp.where(ok, best, -1).astype(jnp.int32)),
            rec[1].at[step].set(jnp.where(ok, g[best], 0)),
            rec[2].at[step].set(jnp.where(ok, metric[best], 0.0)),
            rec[3].at[step].set(jnp.where(ok, d[best], 0.0)),
            rec[4].at[step].set(jnp.where(ok, view_gain, 0)),
        )
        cur = jnp.where(ok, pos[best], cur)
        row = jnp.where(ok, best + 1, row).astype(jnp.int32)
        return step + ok.astype(jnp.int32), marked, cur, row, ~ok, rec

    rec0 = (
        jnp.full(max_steps, -1, jnp.int32),
        jnp.zeros(max_steps, jnp.int32),
        jnp.zeros(max_steps, jnp.float32),
        jnp.zeros(max_steps, jnp.float32),
        jnp.zeros((max_steps, n_views), jnp.int32),
    )
    state = (jnp.int32(0), marked0, jnp.asarray(start, jnp.float32)[:2], jnp.int32(0),
             jnp.bool_(p == 0), rec0)
    step, marked, _, _, _, rec = jax.lax.while_loop(cond, body, state)
    overflow = (step >= max_steps) & (jnp.max(gains(marked), initial=0) >= min_gain)
    return GreedyResult(rec[0], rec[1], rec[2], rec[3], rec[4], step, overflow,
                        marked[:n_voxels])
