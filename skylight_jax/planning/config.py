"""The planner's configuration: `PlannerConfig` (paper section 4.5 defaults) and its options.
"""

from __future__ import annotations

import dataclasses
import math

from skylight_jax.core.checks import budget, choice, number
from skylight_jax.core.errors import ConfigError

__all__ = ["PlannerConfig"]


_GAINS = ("first", "depth")


_DISTANCES = ("straight", "keepout", "terrain")


_TOURS = ("nn", "opt")


_VIEW_RULES = ("seeing", "all")


_MODES = ("open", "closed")


_RESCORES = ("changed", "all")


_UPDATES = ("returns", "carve")


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Informed rover planning settings; defaults are the paper's where it gives them.

    grid_spacing_m: candidate rover grid step, metres (section 4.5: 5 m squares).
    n_pans: pans per position, evenly covering the circle (section 4.5: 8 with a 45 deg FOV).
    tilts_deg: sensor elevations per pan, degrees (section 4.5 says 2 tilts but not which;
        assumption: -10 deg, which looks across the pit at the far wall and the terrain
        beyond, and -30 deg, which looks at the near ground and down the near rim).
    The rover's mast height and keep-out width are the vehicle's (`trajectories.NaiveRoverConfig`),
    passed to `candidate_positions` / `plan_rover_views` as `rover`.
    score_resolution: rays per image side used for scoring (the lidar has 128; scoring a
        subsampled square of the same FOV is the usual next-best-view shortcut, Kruse et al.
        section 2: "a relatively small number of rays").
    gain: "first" (the paper: a ray's first non-EMPTY voxel counts when it is UNSEEN) or
        "depth" (the literature alternative: the UNSEEN voxels along the ray, up to `depth`
        of them, until it reaches an OCCUPIED voxel).
    depth: voxels per ray for gain="depth" (must be 1 for "first").
    min_gain: a position is taken only while it would see at least this many unseen
        voxels (1 = the paper's "until there are no rover positions for which previously
        unseen voxels are visible").
    min_distance_m: distance floor in the metric gain / distance, metres, so a candidate at
        the current position does not divide by zero.
    distance: "straight" (the paper's metric: straight-line distance), "keepout" (the
        tangent-arc-tangent path length around the keep-out disk) or "terrain" (beyond the
        paper: geodesic distance on the prior model's hazard map, `hazards` and `geodesic`;
        candidates are moved to the nearest passable, reachable cell within
        `TerrainConfig.snap_radius_m` or dropped, and score from the model's surface height
        there plus the mast; the route follows the geodesics).
    tour: "nn" (the paper: the chosen positions in greedy nearest-neighbour order from the
        start) or "opt" (`tours.optimize` on the same distances: that order improved by 2-opt
        and Or-opt in JAX and, on a CPU host with fast-tsp installed, fast-tsp's open tour
        from the start; the shorter is the route).
    views: "seeing" (keep a chosen position's views that contribute at least one newly seen
        voxel) or "all" (keep all 16).
    max_steps: static budget of greedy steps (the loop's fixed output size); hitting it with
        gain left sets `overflow`.
    ring_spacing_m: beyond the paper: also offer candidates on a circle just outside the
        keep-out disk, this far apart along it, metres (0 = off, the paper's grid only). The
        grid's cells nearest the disk lie up to a cell beyond its edge, from where less of
        the far wall shows over the near rim.
    mode: "open" (the paper: planned once from the lander model) or "closed" (beyond the
        paper: after each chosen waypoint the rover's real scans there are carved into the
        model and the remaining candidates re-scored before the next greedy choice).
    rescore: closed loop only: "changed" (re-score only the views whose predicted voxels
        changed state, and re-check the chosen position exactly before taking it: the same
        choices as "all", see `closed_loop_plan`) or "all" (re-score every view after each step).
    closed_update: closed loop only: how the real scans enter the planner's model:
        "returns" (their returns are binned OCCUPIED, nothing is carved) or "carve" (as
        `traversal.carve`: also EMPTY along each ray). Carving looks like the natural choice,
        but the rover's grazing rays across the rim and the terrain carve surface voxels
        they pass before their return, and the gain (the first non-EMPTY voxel) never
        counts those again: on the `paper` preset "carve" stops after 9 waypoints at
        88.4 % combined coverage, "returns" after 64 at 90.9 %.
    max_path_m: route budget, metres; ``inf`` (stored as None, the default) is unlimited, as
        for ``trade --budgets``: the greedy sequence stops before
        the first waypoint whose route (the waypoints so far in the order of `tour`, along
        the planning distances; `route.prefix_lengths`) would exceed it; the executed drive
        is cut the same way where the plan is executed on the true terrain.
    surface_unknown: beyond the paper: score on a model where EMPTY voxels with an OCCUPIED
        horizontal neighbour count as UNSEEN (`scoring_model`). A prior's grazing rays
        carve surface voxels they pass through before their return, and the paper's gain
        (the first non-EMPTY voxel) can never count those again (5.9 % of the truth voxels
        of the `paper` preset's lander model are EMPTY). There the open loop then reaches
        93.1 % (99.5 % of the achievable bound) on a 1065 m route, 93.0 % within 716 m. In
        closed mode an EMPTY voxel can turn UNSEEN after each scan, so every view is
        re-scored each step (slow at paper scale).
    oracle: compute the achievable bound in the run (`scenarios.oracle_bound`: the lander
        model plus every candidate view at full lidar resolution).
    """

    grid_spacing_m: float = 5.0  # section 4.5
    n_pans: int = 8  # section 4.5
    tilts_deg: tuple[float, ...] = (-10.0, -30.0)  # assumption, see above
    score_resolution: int = 32
    gain: str = "first"  # section 3.3
    depth: int = 1
    min_gain: int = 1  # section 3.3
    min_distance_m: float = 1.0
    distance: str = "straight"  # section 3.3
    views: str = "seeing"
    max_steps: int = 256
    ring_spacing_m: float = 0.0
    tour: str = "nn"  # section 3.3: nearest neighbour
    mode: str = "open"  # section 3.3: planned once from the lander model
    rescore: str = "changed"
    closed_update: str = "returns"
    max_path_m: float | None = None
    surface_unknown: bool = False
    oracle: bool = True

    def __post_init__(self):
        c = "PlannerConfig"
        object.__setattr__(self, "tilts_deg", tuple(
            number(c, f"tilts_deg[{i}]", t, -90.0, 90.0, unit="degrees")
            for i, t in enumerate(self.tilts_deg)))
        number(c, "grid_spacing_m", self.grid_spacing_m, 0, lo_open=True, unit="metres")
        number(c, "min_distance_m", self.min_distance_m, 0, lo_open=True, unit="metres")
        number(c, "ring_spacing_m", self.ring_spacing_m, 0, unit="metres")
        for name in ("n_pans", "score_resolution", "max_steps", "depth", "min_gain"):
            number(c, name, getattr(self, name), 1, integer=True)
        if not self.tilts_deg:
            raise ConfigError("PlannerConfig.tilts_deg must be 1+ angles in [-90, 90] degrees, "
                              "got ()")
        choice(c, "gain", self.gain, _GAINS)
        if self.gain == "first" and self.depth != 1:
            raise ConfigError(f"PlannerConfig.depth must be 1 when gain='first', got "
                              f"{self.depth}")
        choice(c, "distance", self.distance, _DISTANCES)
        choice(c, "views", self.views, _VIEW_RULES)
        choice(c, "tour", self.tour, _TOURS)
        choice(c, "mode", self.mode, _MODES)
        choice(c, "rescore", self.rescore, _RESCORES)
        choice(c, "closed_update", self.closed_update, _UPDATES)
        limit = budget(c, "max_path_m", self.max_path_m)
        # unlimited (inf as typed, or None) is stored as None, the default
        object.__setattr__(self, "max_path_m", None if math.isinf(limit) else limit)
        for name in ("oracle", "surface_unknown"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"PlannerConfig.{name} must be true or false, got "
                                  f"{getattr(self, name)!r}")

    @property
    def n_views(self) -> int:
        """Views per candidate position: pans x tilts."""
        return self.n_pans * len(self.tilts_deg)
