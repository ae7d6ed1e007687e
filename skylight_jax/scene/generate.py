"""Synthetic lunar skylight scenes: fractal terrain, craters, rocks and a true 3D pit.

Host-side builder (numpy only, no JAX): `make_scene(cfg)` returns a `Scene` whose `mesh` is a
`trimesh.Trimesh` that the ray caster, the renderer and the ground-truth voxelizer consume.

Frame: x east, y north, z up, metres. The pit centre is at x = y = 0 and the terrain is shifted
so that its mean height on the rim circle is z = 0; the pit floor is at z = -pit_depth.

The mesh has three parts joined without cracks (they share vertices, so the only open edges
of the whole mesh are the outer border of the terrain square):

- terrain: a regular heightfield lattice of post spacing ``h <= spacing`` (the lattice is
  symmetric about the pit centre, so ``h = terrain_size / (2 * ceil(terrain_size / (2 *
  spacing)))``), two triangles per cell, with the cells near the pit removed;
- pit: the wall is a ring-indexed surface (angles x depth levels) whose radius grows below the
  rim by `pit_undercut` (an overhanging ceiling), the floor is a heightfield disc with a
  rubble mound (a talus cone of collapsed ceiling), and zipper strips join the wall's top ring
  to the terrain's cut boundary and the wall's bottom ring to the floor's boundary.
- a crater instead of a pit: a NEGATIVE `pit_undercut` makes the wall recede inward with depth
  to the floor radius ``pit_radius + pit_undercut``: a bowl whose depth is quadratic in the
  radius (a paraboloid, the bowl of `crater_profile`, truncated by the flat floor), and a
  NEGATIVE `funnel_depth_ratio` raises the terrain toward the rim instead of lowering it (an
  ejecta rim decaying as ``r**-3``, the flank of `crater_profile`). Together they give a
  simple crater with a raised rim and a flat floor (the `polar` preset). The same mesh parts
  and the same ring-indexed wall carry it; the floor heightfield (`Scene.floor`) then also
  holds the bowl's nominal wall heights between the floor and the rim, so that `heightmap`
  and every consumer of ``Scene.floor`` inside the rim get the top-visible surface.
- optionally (`far_spacing`), the terrain outside a centred square of side `fine_size` is
  meshed on every k-th post only; the coarse cells along the seam are fan-triangulated
  through the fine posts on their shared edge, so there are no T-junctions (no cracks). The
  heightfield itself (`Scene.terrain`) stays at full resolution everywhere, so in the far
  field the mesh is a coarser interpolation of it (sub-post craters and rocks alias there);
- craters and rocks are stamped into the terrain heightfield (they are not separate meshes);
  rocks are snapped to lattice posts so that every rock raises at least one post by its
  height, even rocks smaller than the spacing.

Triangles are wound counter-clockwise seen from the open side: terrain and floor normals point
up, wall normals point into the pit.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib

import numpy as np
import trimesh

from skylight_jax.core.checks import DerivedDefaults, number
from skylight_jax.core.errors import ConfigError, one_line

__all__ = [
    "SceneConfig",
    "Scene",
    "Heightfield",
    "make_scene",
    "load_dem",
    "draw_craters",
    "draw_rocks",
    "crater_profile",
    "crater_count_mean",
    "fractal_field",
    "CRATER_EXTENT",
]

# Radius, in crater radii, at which a crater's ejecta blanket has decayed to zero.
CRATER_EXTENT = 2.5
# Largest number of lattice posts a scene may have (memory guard: ~1 GB of mesh arrays).
_MAX_POSTS = 40_000_000
# Elements per batch when stamping craters and rocks (bounds temporary memory).
_STAMP_BUDGET = 1 << 22


@dataclasses.dataclass(frozen=True)
class SceneConfig(DerivedDefaults):
    """Scene parameters; the defaults are the paper's (Sec. 5, Fig. 3).

    Sizes are in metres, densities per square metre. Size-frequency laws are cumulative:
    ``N(>= D) = crater_a * D**-2`` craters per m^2 for ``crater_d_min <= D <= crater_d_max``
    and ``N(>= D) = rock_density * (D / rock_d_min)**-rock_exponent`` rocks per m^2 for
    ``rock_d_min <= D <= rock_d_max``.

    Derived fields (``None``, the default; `resolved` fills them in) take the paper's value,
    or the largest value that fits the other fields when that is less; an explicit value is
    checked against the same limit:

    - crater_d_max: 100 m, at most the diameter whose keep-out disc (pit + ejecta,
      ``CRATER_EXTENT / 2`` crater diameters) leaves ~5 % of the terrain free;
    - rock_d_max: 2 m, at most pit_radius / 2;
    - wall_roughness: 0.2 m, at most spacing;
    - floor_roughness: 0.1 m, at most pit_depth / 10;
    - roughness_rms: 1 m, at most pit_depth / 4;
    - funnel_width_ratio: 2/3, at most what keeps the funnel 4 spacings inside the terrain.
    """

    terrain_size: float = 600.0  # Fig. 3: "Section shown is 600m long" (square, metres)
    spacing: float = 0.5  # Sec. 5: mesh finer than the 0.5 m ground-truth voxels (metres)
    target_size: float = 100.0  # square target area centred on the pit (metres)
    pit_radius: float = 30.0  # Fig. 3: skylight diameter 60 m
    pit_depth: float = 40.0  # Fig. 3: depth 40 m
    # metres the wall recedes beneath the rim (Tranquillitatis >= 10); negative: the wall
    # recedes INWARD, a crater's bowl (floor radius pit_radius + pit_undercut > 0), with the
    # depth quadratic in the radius (z - z_rim ~ r^2 - pit_radius^2, like `crater_profile`)
    pit_undercut: float = 0.0
    seed: int = 0
    # Fraction of the pit depth over which the undercut develops (smoothstep in depth; a bowl,
    # negative undercut, reaches the floor radius at this depth fraction: 1 for a whole bowl).
    undercut_lip: float = 0.25
    # A funnel: the terrain slopes down toward the rim over funnel_width = funnel_width_ratio *
    # pit_radius metres outside it, dropping funnel_depth = funnel_depth_ratio * pit_depth
    # metres to the lip of the vertical wall (z = -funnel_depth * t^2, t = 1 at the lip;
    # lunar pits have such sloping outer walls above their steep ones).
    # Assumption, not in the paper: its rover "densely covered" the walls (Fig. 8b, sec. 5.2)
    # from 7.5 m beyond the rim, which a sharp-rimmed 40 m cylinder does not allow (the sight
    # line over the lip reaches ~12 m down the far wall, 29 % of the wall coverage measured);
    # 20 m x 5 m (for the paper's 30 m x 40 m pit) lets the rover see the far wall down to the
    # floor but not the floor's centre, as the paper describes. A width ratio of 0 gives a
    # sharp rim (the depth ratio is then ignored).
    # A negative depth ratio raises a rim instead: the terrain rises by -funnel_depth to the
    # lip as a crater's ejecta rim, z = -funnel_depth * (rho^-3 - e^-3) / (1 - e^-3) with
    # rho = r / pit_radius and e = 1 + funnel_width_ratio (the flank of `crater_profile`,
    # which is this with e = CRATER_EXTENT = 2.5); Pike 1977: rim height ~0.04 D.
    # pit_depth is still measured from the undisturbed terrain (z = 0) to the floor.
    funnel_width_ratio: float | None = None  # derived: see `resolved`
    funnel_depth_ratio: float = 0.125
    wall_roughness: float | None = None  # rms radial roughness of the wall (metres), derived
    floor_roughness: float | None = None  # rms roughness of the pit floor (metres), derived
    mound_height: float = 0.2  # rubble mound height as a fraction of pit_depth
    mound_radius: float = 0.6  # rubble mound base radius as a fraction of the floor radius
    roughness_rms: float | None = None  # rms height of the fractal roughness (m), derived
    roughness_hurst: float = 0.8  # Hurst exponent of the fractal roughness, in (0, 1]
    crater_a: float = 0.08  # N(>=D) = a D^-2 per m^2; a ~ 0.08 is steady state (mature mare)
    crater_d_min: float = 2.0  # smallest stamped crater diameter (metres)
    crater_d_max: float | None = None  # largest stamped crater diameter (metres), derived
    crater_depth_ratio: tuple[float, float] = (0.1, 0.2)  # fresh crater depth/diameter range
    crater_rim_ratio: float = 0.04  # rim height / diameter (Pike 1977: ~0.036 D^1.014)
    rock_density: float = 0.03  # rocks >= rock_d_min per m^2 (Surveyor sites: 0.01-0.1)
    rock_d_min: float = 0.25  # metres
    rock_d_max: float | None = None  # metres, derived
    rock_exponent: float = 2.5  # cumulative power-law exponent of rock diameters
    rock_height_ratio: float = 0.5  # rock height / diameter
    dem_path: str | None = None  # optional base terrain: .npy or GeoTIFF (.tif/.tiff)
    dem_spacing: float | None = None  # post spacing of a .npy DEM (metres)
    # Optional coarse far field: outside a centred square of side `fine_size` (default twice
    # the target area) the terrain is meshed every `far_spacing` metres (rounded to a whole
    # multiple of the fine spacing). None: uniform `spacing` everywhere (the default).
    far_spacing: float | None = None
    fine_size: float | None = None

    def __post_init__(self):
        ts, sp, tg, r, d, u, fw_hi = self._check_geometry()
        self._set_derived(self._derived_limits(ts, sp, r, d, u, fw_hi))
        self._check_surface(sp, tg, ts)

    def _check_geometry(self) -> tuple:
        """Validates the sizes; (terrain_size, spacing, target_size, pit_radius, pit_depth,
        pit_undercut, the largest funnel_width_ratio)."""
        c = "SceneConfig"
        ts = number(c, "terrain_size", self.terrain_size, 0, lo_open=True, unit="metres")
        sp = number(c, "spacing", self.spacing, 0, lo_open=True, unit="metres")
        tg = number(c, "target_size", self.target_size, 0, ts, lo_open=True, unit="metres")
        r = number(c, "pit_radius", self.pit_radius, 0, lo_open=True, unit="metres")
        d = number(c, "pit_depth", self.pit_depth, 0, lo_open=True, unit="metres")
        number(c, "seed", self.seed, 0, integer=True)
        number(c, "spacing", sp, 0, min(r, d) / 4, lo_open=True,
               unit="metres (pit_radius / 4 and pit_depth / 4)")
        u = number(c, "pit_undercut", self.pit_undercut, -(r - 3 * sp), r, hi_open=True,
                   unit="metres (< pit_radius; a bowl's floor radius >= 3 spacings)")
        if 2 * max(r, r + u) >= tg:
            raise ConfigError(
                f"SceneConfig.pit_radius + pit_undercut must be < target_size / 2 = {tg / 2}, "
                f"got {r + u}")
        n_posts = (2 * math.ceil(ts / (2 * sp) - 1e-9) + 1) ** 2
        if n_posts > _MAX_POSTS:
            raise ConfigError(
                f"SceneConfig.spacing must be >= {ts / (2 * math.sqrt(_MAX_POSTS) / 2):.4g} "
                f"for terrain_size {ts} (at most {_MAX_POSTS} posts), got {sp}")
        number(c, "undercut_lip", self.undercut_lip, 0, 1, lo_open=True)
        fw_hi = min(2.0, (ts / 2 - 4 * sp) / r - 1)
        if fw_hi < 0:
            raise ConfigError(f"SceneConfig.pit_radius must be <= {ts / 2 - 4 * sp:.4g} metres "
                              f"so the pit fits the terrain, got {r}")
        return ts, sp, tg, r, d, u, fw_hi

    def _derived_limits(self, ts, sp, r, d, u, fw_hi) -> dict:
        """Validates the fields whose range depends on the sizes; {field: derived value}
        of those left None (the paper's value, clipped to the range)."""
        c = "SceneConfig"
        dmin = number(c, "crater_d_min", self.crater_d_min, 0, lo_open=True, unit="metres")
        # The largest crater's keep-out disc (pit + ejecta) must leave room on the terrain:
        # a radius of at most 1.2 half-sides leaves ~5 % of the square free.
        dmax_hi = (1.2 * ts / 2 - max(r, r + u) - 2 * sp) / (CRATER_EXTENT / 2)
        rmin = number(c, "rock_d_min", self.rock_d_min, 0, lo_open=True, unit="metres")
        limits = {"funnel_width_ratio": (2.0 / 3.0, 0.0, fw_hi, ""),
                  "wall_roughness": (0.2, 0.0, sp, "metres (spacing)"),
                  "floor_roughness": (0.1, 0.0, d / 10, "metres (pit_depth / 10)"),
                  "roughness_rms": (1.0, 0.0, d / 4, "metres (pit_depth / 4)"),
                  "crater_d_max": (100.0, dmin, dmax_hi, "metres (fits the terrain)"),
                  "rock_d_max": (2.0, rmin, r / 2, "metres (pit_radius / 2)")}
        derived = {}
        for name, (paper, lo, hi, unit) in limits.items():
            value = getattr(self, name)
            if value is None:
                value = min(paper, hi)
                lo_open = name == "crater_d_max"
                if value < lo or (lo_open and value == lo):
                    # the lower bound is another field: name that one
                    other = {"crater_d_max": "crater_d_min", "rock_d_max": "rock_d_min"}[name]
                    raise ConfigError(f"SceneConfig.{other} must be {'<' if lo_open else '<='} "
                                      f"{name} = {value:.4g} metres, got {lo}")
                derived[name] = value
            else:
                number(c, name, value, lo, hi, lo_open=name == "crater_d_max", unit=unit)
        return derived

    def _check_surface(self, sp, tg, ts) -> None:
        """Validates the shape, crater, rock and DEM fields."""
        c = "SceneConfig"
        number(c, "funnel_depth_ratio", self.funnel_depth_ratio, -0.5, 0.5,
               unit="(negative: a raised rim)")
        number(c, "mound_height", self.mound_height, 0, 0.5)
        number(c, "mound_radius", self.mound_radius, 0, 0.8)
        number(c, "roughness_hurst", self.roughness_hurst, 0, 1, lo_open=True)
        number(c, "crater_a", self.crater_a, 0, 1)
        ratio = tuple(self.crater_depth_ratio)
        if len(ratio) != 2:
            raise ConfigError(f"SceneConfig.crater_depth_ratio must be a pair (lo, hi), "
                              f"got {self.crater_depth_ratio!r}")
        lo_r = number(c, "crater_depth_ratio[0]", ratio[0], 0, 0.5, lo_open=True)
        number(c, "crater_depth_ratio[1]", ratio[1], lo_r, 0.5)
        object.__setattr__(self, "crater_depth_ratio", (float(ratio[0]), float(ratio[1])))
        number(c, "crater_rim_ratio", self.crater_rim_ratio, 0, 0.2)
        number(c, "rock_density", self.rock_density, 0, 10, unit="per m^2")
        number(c, "rock_exponent", self.rock_exponent, 0, lo_open=True)
        number(c, "rock_height_ratio", self.rock_height_ratio, 0, 1)
        if self.dem_path is not None:
            p = pathlib.Path(self.dem_path)
            if p.suffix.lower() not in (".npy", ".tif", ".tiff"):
                raise ConfigError(f"SceneConfig.dem_path must end in .npy, .tif or .tiff, "
                                  f"got {self.dem_path!r}")
            if p.suffix.lower() == ".npy":
                number(c, "dem_spacing", self.dem_spacing, 0, lo_open=True, unit="metres")
        if self.dem_spacing is not None:
            number(c, "dem_spacing", self.dem_spacing, 0, lo_open=True, unit="metres")
        if self.far_spacing is not None:
            number(c, "far_spacing", self.far_spacing, sp, tg / 4, unit="metres")
        if self.fine_size is not None:
            number(c, "fine_size", self.fine_size, tg, ts, unit="metres")

    @property
    def funnel_width(self) -> float:
        """metres: horizontal extent of the funnel outside the rim."""
        return self.value_of("funnel_width_ratio") * self.pit_radius

    @property
    def funnel_depth(self) -> float:
        """metres: the drop from the undisturbed terrain to the lip of the wall (negative: a
        raised rim, the lip that far above the undisturbed terrain)."""
        return (self.funnel_depth_ratio * self.pit_depth if self.value_of("funnel_width_ratio") > 0
                else 0.0)

    @classmethod
    def small(cls, **overrides) -> SceneConfig:
        """A small scene for tests: 120 m square at 1 m spacing (~30k triangles, < 1 s).

        Its 10 m pit keeps a sharp rim (no funnel): at this scale a rover at the keep-out
        edge would otherwise see most of the floor.
        """
        params = dict(terrain_size=120.0, spacing=1.0, target_size=60.0, pit_radius=10.0,
                      pit_depth=12.0, crater_d_min=2.0, crater_d_max=20.0, rock_d_max=1.5,
                      roughness_rms=0.5, funnel_width_ratio=0.0)
        params.update(overrides)
        return cls(**params)

    @property
    def lattice(self) -> tuple[int, float, int, int]:
        """The terrain lattice: (n, h, k, f).

        Posts sit at ``(i - n) * h`` for i in [0, 2 n] along x and y (symmetric about the pit,
        ``h <= spacing``). The far field uses every k-th post (k = 1 without `far_spacing`);
        the full-resolution square spans posts [n - f, n + f] (f = n without `far_spacing`).
        """
        half = self.terrain_size / 2
        if self.far_spacing is None:
            n = math.ceil(half / self.spacing - 1e-9)
            return n, half / n, 1, n
        k = max(1, round(self.far_spacing / self.spacing))
        n = k * math.ceil(half / (k * self.spacing) - 1e-9)
        h = half / n
        fine_half = (2 * self.target_size if self.fine_size is None else self.fine_size) / 2
        f = min(n, k * math.ceil(min(fine_half, half) / (k * h) - 1e-9))
        return n, h, k, f

    @property
    def lattice_spacing(self) -> float:
        """The fine post spacing h <= spacing of the symmetric terrain lattice (metres)."""
        return self.lattice[1]

    @property
    def far_lattice_spacing(self) -> float:
        """The far-field post spacing k h (metres); equal to `lattice_spacing` if uniform."""
        _, h, k, _ = self.lattice
        return k * h

    @property
    def floor_radius(self) -> float:
        """Radius of the pit floor = the wall radius at its bottom (metres)."""
        return self.pit_radius + self.pit_undercut

    @property
    def outer_radius(self) -> float:
        """The wall's largest radius (metres): the floor radius under an overhang, the rim
        radius of a bowl (negative undercut)."""
        return max(self.pit_radius, self.floor_radius)


@dataclasses.dataclass(frozen=True, eq=False)
class Heightfield:
    """A square-lattice heightfield: ``z[iy, ix]`` at ``(lo + ix * h, lo + iy * h)``."""

    lo: float
    h: float
    z: np.ndarray  # (ny, nx) float64, metres

    @property
    def coords(self) -> tuple[np.ndarray, np.ndarray]:
        ny, nx = self.z.shape
        return self.lo + np.arange(nx) * self.h, self.lo + np.arange(ny) * self.h

    def sample(self, x, y) -> np.ndarray:
        """Bilinear heights at (x, y) (any broadcastable shapes); clamped at the border."""
        ny, nx = self.z.shape
        fx = np.clip((np.asarray(x, np.float64) - self.lo) / self.h, 0, nx - 1)
        fy = np.clip((np.asarray(y, np.float64) - self.lo) / self.h, 0, ny - 1)
        ix = np.minimum(np.floor(fx).astype(np.int64), nx - 2)
        iy = np.minimum(np.floor(fy).astype(np.int64), ny - 2)
        tx, ty = fx - ix, fy - iy
        z = self.z
        z0 = z[iy, ix] * (1 - tx) + z[iy, ix + 1] * tx
        z1 = z[iy + 1, ix] * (1 - tx) + z[iy + 1, ix + 1] * tx
        return z0 * (1 - ty) + z1 * ty


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """A built scene: the mesh plus the metadata planners and metrics need.

    mesh: trimesh.Trimesh, metres, world frame.
    pit_center: (2,) float64, [0, 0]. pit_radius, pit_depth: metres (rim radius; rim-to-floor).
    floor_radius: metres, the radius of the wall's bottom (pit_radius + pit_undercut; less than
        pit_radius for a crater's bowl).
    target_bounds: ((xmin, ymin), (xmax, ymax)) metres.
    craters: (n, 3) float64 [x, y, D]; rocks: (m, 3) float64 [x, y, D], metres.
    terrain: Heightfield of the terrain before the pit was cut (craters and rocks included).
    floor: Heightfield of the pit floor (local lattice around the pit centre); for a bowl
        (floor_radius < pit_radius) it also holds the bowl's nominal (roughness-free) heights
        out to the rim, so it is the top-visible surface everywhere inside the rim.
    """

    mesh: trimesh.Trimesh
    config: SceneConfig
    pit_center: np.ndarray
    pit_radius: float
    pit_depth: float
    floor_radius: float
    target_bounds: tuple[tuple[float, float], tuple[float, float]]
    craters: np.ndarray
    rocks: np.ndarray
    terrain: Heightfield
    floor: Heightfield

    @property
    def parts(self) -> dict[str, slice]:
        """Face index ranges of the mesh parts: terrain, wall, rim_join, floor, floor_join."""
        counts = self.mesh.metadata["skylight_jax"]["parts"]
        ends = np.cumsum(list(counts.values()))
        return {k: slice(int(e - c), int(e)) for (k, c), e in zip(counts.items(), ends,
                                                                    strict=True)}

    def terrain_height(self, xy) -> np.ndarray:
        """z of the terrain surface (the ground outside the pit) at horizontal points.

        xy: (..., 2) float, metres. Returns (...,) float64 metres, bilinear in the terrain
        lattice, clamped at the terrain border. Inside the rim it returns the surface the pit
        was cut from (not the floor): use `heightmap` for the top-visible surface. With a
        coarse far field it samples the full-resolution heightfield, which the far-field mesh
        matches at its posts only.
        """
        xy = np.asarray(xy, dtype=np.float64)
        if xy.shape[-1:] != (2,):
            raise ValueError(f"xy must have shape (..., 2), got {xy.shape}")
        return self.terrain.sample(xy[..., 0], xy[..., 1])

    def heightmap(self, spacing: float | None = None):
        """The top-visible surface (terrain outside the rim, the pit floor inside).

        spacing: metres, default the lattice spacing. Returns (xs (nx,), ys (ny,), z (ny, nx))
        float64 metres over the whole terrain square; row 0 is the southernmost (ys ascending).
        """
        h = self.config.lattice_spacing if spacing is None else number(
            "Scene.heightmap", "spacing", spacing, 0, lo_open=True, unit="metres")
        half = self.config.terrain_size / 2
        n = int(math.floor(2 * half / h + 1e-9)) + 1
        xs = -half + np.arange(n) * h
        ys = xs.copy()
        gx, gy = np.meshgrid(xs, ys)
        z = self.terrain.sample(gx, gy)
        inside = np.hypot(gx, gy) < self.pit_radius
        z[inside] = self.floor.sample(gx[inside], gy[inside])
        return xs, ys, z

    def export(self, path) -> pathlib.Path:
        """Write the mesh to ``path``: PLY (.ply, binary) or glTF binary (.glb) by suffix."""
        path = pathlib.Path(path)
        kind = path.suffix.lower().lstrip(".")
        if kind not in ("ply", "glb"):
            raise ValueError(f"export path must end in .ply or .glb, got {str(path)!r}")
        path.parent.mkdir(parents=True, exist_ok=True)
        self.mesh.export(str(path), file_type=kind)
        return path


# ----------------------------------------------------------------------------- random fields


def fractal_field(rng: np.random.Generator, shape, hurst: float, rms: float) -> np.ndarray:
    """A periodic fractional-Brownian-like surface by spectral synthesis.

    The amplitude spectrum falls as ``k**-(hurst + 1)`` (power ``k**-(2 hurst + 2)``), the
    mean is removed and the result scaled to the given rms. Returns ``shape`` float64.
    """
    shape = tuple(int(s) for s in shape)
    if rms == 0:
        return np.zeros(shape)
    f = np.fft.rfft2(rng.standard_normal(shape))
    ky = np.fft.fftfreq(shape[0])[:, None]
    kx = np.fft.rfftfreq(shape[1])[None, :]
    k = np.hypot(kx, ky)
    k[0, 0] = 1.0
    f *= k ** -(hurst + 1.0)
    f[0, 0] = 0.0
    field = np.fft.irfft2(f, s=shape)
    std = field.std()
    return field * (rms / std) if std > 0 else field


def _truncated_power_law(rng, n, d_min, d_max, exponent):
    """n diameters with cumulative law N(>=D) ~ D^-exponent on [d_min, d_max] (inverse CDF)."""
    u = rng.random(n)
    a, b = d_min ** -exponent, d_max ** -exponent
    return (a - u * (a - b)) ** (-1.0 / exponent)


def crater_count_mean(cfg: SceneConfig) -> float:
    """Expected number of craters in [crater_d_min, crater_d_max] over the terrain square."""
    cfg = cfg.resolved()
    return cfg.crater_a * cfg.terrain_size ** 2 * (cfg.crater_d_min ** -2 - cfg.crater_d_max ** -2)


def _place_outside(rng, n, half, keepout):
    """n uniform points on the square [-half, half]^2 outside discs |p| < keepout (n,)."""
    pts = rng.uniform(-half, half, size=(n, 2))
    bad = np.hypot(pts[:, 0], pts[:, 1]) < keepout
    for _ in range(10_000):
        if not bad.any():
            return pts
        pts[bad] = rng.uniform(-half, half, size=(int(bad.sum()), 2))
        bad = np.hypot(pts[:, 0], pts[:, 1]) < keepout
    raise RuntimeError("could not place features outside the pit keep-out disc")


def draw_craters(cfg: SceneConfig, rng: np.random.Generator) -> np.ndarray:
    """Crater population: (n, 4) float64 [x, y, D, depth_ratio].

    The count is Poisson with mean `crater_count_mean(cfg)`; diameters follow the truncated
    cumulative law N(>=D) ~ D^-2 exactly; centres are uniform over the terrain square outside
    a keep-out disc that keeps each crater's ejecta off the pit rim (a crater drawn inside it
    is moved, not dropped, so the size law is unbiased).
    """
    cfg = cfg.resolved()
    n = int(rng.poisson(crater_count_mean(cfg)))
    d = _truncated_power_law(rng, n, cfg.crater_d_min, cfg.crater_d_max, 2.0)
    keep = cfg.outer_radius + CRATER_EXTENT * d / 2 + 2 * cfg.lattice_spacing
    xy = _place_outside(rng, n, cfg.terrain_size / 2, keep)
    lo, hi = cfg.crater_depth_ratio
    ratio = rng.uniform(lo, hi, size=n)
    return np.column_stack([xy, d, ratio])


def draw_rocks(cfg: SceneConfig, rng: np.random.Generator) -> np.ndarray:
    """Rock population: (m, 3) float64 [x, y, D], centres snapped to lattice posts."""
    cfg = cfg.resolved()
    m = int(rng.poisson(cfg.rock_density * cfg.terrain_size ** 2))
    d = _truncated_power_law(rng, m, cfg.rock_d_min, cfg.rock_d_max, cfg.rock_exponent)
    h = cfg.lattice_spacing
    keep = cfg.pit_radius + d / 2 + 3 * h
    xy = _place_outside(rng, m, cfg.terrain_size / 2, keep)
    xy = np.clip(np.rint(xy / h) * h, -cfg.terrain_size / 2, cfg.terrain_size / 2)
    # Snapping may pull a rock a fraction of a post towards the pit; keep-out has 3 h margin.
    return np.column_stack([xy, d])


def _stamp(shape, lo, h, cx, cy, reach, profile) -> np.ndarray:
    """Sum of radial stamps on a lattice, each evaluated only in its own window.

    shape: (ny, nx) lattice; lo, h: coordinate of post 0 and spacing (metres).
    cx, cy, reach: (k,) centres and support radii (metres).
    profile(dist (b, w, w), idx (b,)) -> heights (b, w, w) for the stamps `idx`.
    Returns (ny, nx) float64, the summed heights. Stamps are grouped by window size and
    batched so that at most ~_STAMP_BUDGET window posts exist at a time.
    """
    ny, nx = shape
    out = np.zeros(ny * nx)
    if len(cx) == 0:
        return out.reshape(shape)
    half_w = np.ceil(reach / h).astype(np.int64) + 1
    order = np.argsort(half_w, kind="stable")
    splits = np.flatnonzero(np.diff(half_w[order])) + 1
    for group in np.split(order, splits):
        w = int(half_w[group[0]])
        off = np.arange(-w, w + 1)
        batch = max(1, _STAMP_BUDGET // (2 * w + 1) ** 2)
        for s in range(0, len(group), batch):
            idx = group[s:s + batch]
            ix = np.rint((cx[idx] - lo) / h).astype(np.int64)[:, None, None] + off[None, None, :]
            iy = np.rint((cy[idx] - lo) / h).astype(np.int64)[:, None, None] + off[None, :, None]
            ix, iy = np.broadcast_arrays(ix, iy)
            dist = np.hypot(lo + ix * h - cx[idx, None, None], lo + iy * h - cy[idx, None, None])
            val = profile(dist, idx)
            ok = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny) & (val != 0)
            out += np.bincount((iy * nx + ix)[ok], weights=val[ok], minlength=ny * nx)
    return out.reshape(shape)


def crater_profile(r, depth_ratio, rim_ratio):
    """Fresh-crater height over the pre-impact surface, in units of the diameter D.

    r: distance from the centre in crater radii (any shape). Inside (r < 1) a parabolic bowl
    from the floor, ``rim_ratio - depth_ratio`` (depth is rim-to-floor), to the rim crest,
    ``rim_ratio``; outside an ejecta blanket decaying as ``r**-3`` that reaches 0 at
    r = CRATER_EXTENT. Returns heights / D.
    """
    r = np.asarray(r, dtype=np.float64)
    bowl = rim_ratio - depth_ratio * (1.0 - r * r)
    safe = np.maximum(r, 1.0)
    e3 = CRATER_EXTENT ** -3
    ejecta = rim_ratio * (safe ** -3 - e3) / (1.0 - e3)
    return np.where(r < 1.0, bowl, np.where(r < CRATER_EXTENT, ejecta, 0.0))


# ----------------------------------------------------------------------------- DEM base terrain


def load_dem(cfg: SceneConfig) -> tuple[np.ndarray, float]:
    """Read the configured DEM: ((rows, cols) float64 heights, post spacing in metres).

    Row 0 is the north edge and column 0 the west edge (GeoTIFF order); the DEM's centre is
    placed on the pit centre. GeoTIFFs need the `dem` extra (rasterio, imported lazily).
    """
    # The file is read here, not when the config is made, so that a config (or a run's
    # results.json) naming a DEM loads on a machine without that file.
    path = pathlib.Path(cfg.dem_path)
    if not path.is_file():
        raise ConfigError(f"SceneConfig.dem_path must be an existing file, got {cfg.dem_path!r}")
    if path.suffix.lower() == ".npy":
        try:
            z = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise ConfigError(f"SceneConfig.dem_path must be a readable .npy array, got "
                              f"{cfg.dem_path!r} ({one_line(e)})") from None
        post = float(cfg.dem_spacing)
    else:
        try:
            import rasterio
        except ImportError:  # pragma: no cover - depends on the optional extra
            raise ConfigError("SceneConfig.dem_path: reading a GeoTIFF DEM needs rasterio: "
                              "pip install 'skylight_jax[dem]'") from None
        try:
            with rasterio.open(path) as src:
                z = src.read(1, masked=True).astype(np.float64).filled(np.nan)
                post_x, post_y = abs(src.transform.a), abs(src.transform.e)
        except rasterio.errors.RasterioError as e:
            raise ConfigError(f"SceneConfig.dem_path must be a readable GeoTIFF, got "
                              f"{cfg.dem_path!r} ({one_line(e)})") from None
        if not math.isclose(post_x, post_y, rel_tol=1e-3):
            raise ConfigError(f"SceneConfig.dem_path must have square posts, got "
                              f"{post_x} x {post_y} m")
        post = float(cfg.dem_spacing) if cfg.dem_spacing is not None else post_x
    try:
        z = np.asarray(z, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError(f"SceneConfig.dem_path must hold numbers, got dtype {z.dtype}") from None
    if z.ndim != 2 or min(z.shape) < 2:
        raise ConfigError(f"SceneConfig.dem_path must hold a 2-D array of at least 2 x 2 posts, "
                         f"got shape {z.shape}")
    if not np.all(np.isfinite(z)):
        raise ConfigError(f"SceneConfig.dem_path must hold finite heights, got "
                         f"{int(np.sum(~np.isfinite(z)))} NaN/inf/nodata posts")
    extent = (min(z.shape) - 1) * post
    if extent < cfg.terrain_size * (1 - 1e-9):
        raise ConfigError(f"SceneConfig.dem_path must cover terrain_size = {cfg.terrain_size} m, "
                         f"got a DEM of {z.shape} posts x {post} m = {extent} m")
    return z, post


def _resample_dem(z, post, coords) -> np.ndarray:
    """Bilinear resampling of a north-up DEM onto the lattice ``coords`` x ``coords``."""
    rows, cols = z.shape
    # Flip rows so that index 0 is the south edge, like the lattice.
    field = Heightfield(lo=0.0, h=1.0, z=z[::-1])
    fx = coords / post + (cols - 1) / 2
    fy = coords / post + (rows - 1) / 2
    return field.sample(fx[None, :], fy[:, None])


# ----------------------------------------------------------------------------- mesh pieces


def _smoothstep(t):
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _grid_faces(cell_mask: np.ndarray) -> np.ndarray:
    """Two CCW (seen from +z) triangles per masked cell of a lattice of posts.

    cell_mask: (ny - 1, nx - 1) bool; post (ix, iy) has id ``iy * nx + ix``.
    Returns (2 k, 3) int64 post ids.
    """
    nx = cell_mask.shape[1] + 1
    iy, ix = np.nonzero(cell_mask)
    v00 = iy * nx + ix
    v10 = v00 + 1
    v01 = v00 + nx
    v11 = v01 + 1
    t1 = np.stack([v00, v10, v11], axis=-1)
    t2 = np.stack([v00, v11, v01], axis=-1)
    return np.stack([t1, t2], axis=1).reshape(-1, 3)


def _boundary_posts(cell_mask: np.ndarray) -> np.ndarray:
    """Post ids touching both a masked and an unmasked cell (the mask's boundary loop)."""
    nx = cell_mask.shape[1] + 1
    m = np.pad(cell_mask, 1).astype(np.int8)
    touching = m[:-1, :-1] + m[:-1, 1:] + m[1:, :-1] + m[1:, 1:]  # (ny, nx) masked cells per post
    iy, ix = np.nonzero((touching > 0) & (touching < 4))
    return iy * nx + ix


def _zipper(inner, inner_xy, outer, outer_xy) -> np.ndarray:
    """Triangulate the strip between two closed loops that are star-shaped about the origin.

    inner, outer: (a,), (b,) vertex ids in counter-clockwise order, both starting near the
    same polar angle; inner_xy, outer_xy: their (a, 2), (b, 2) horizontal positions (metres).
    Each step adds one triangle that advances one loop by one vertex (so every loop edge is
    used exactly once: the strip shares its edges with the surfaces on either side and
    leaves no crack). The loop whose next vertex comes first in polar angle advances, unless
    its triangle would be wound clockwise in plan view and the other one would not (at the
    steps of a staircase boundary). When every triangle is counter-clockwise the
    strip covers the region between the loops exactly once (a degree argument), which the
    tests check. Returns (a + b, 3) int64 ids, wound CCW seen from +z.
    """
    a, b = len(inner), len(outer)
    pi_xy = np.concatenate([inner_xy, inner_xy[:1]])
    po_xy = np.concatenate([outer_xy, outer_xy[:1]])
    ii = np.concatenate([inner, inner[:1]])
    oo = np.concatenate([outer, outer[:1]])
    # Unwrapped polar angles, so that both loops advance in step around the origin.
    ang_i = np.unwrap(np.arctan2(pi_xy[:, 1], pi_xy[:, 0]))
    ang_o = np.unwrap(np.arctan2(po_xy[:, 1], po_xy[:, 0]))
    ang_o += 2 * np.pi * np.round((ang_i[0] - ang_o[0]) / (2 * np.pi))

    def ccw(p, q, r):
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    tris = np.empty((a + b, 3), np.int64)
    i = j = 0
    for n in range(a + b):
        if i < a and j < b:
            # Advance the loop whose next vertex comes first in angle, unless that triangle
            # would be clockwise in plan view (at staircase steps) and the other is not.
            step_inner = ang_i[i + 1] <= ang_o[j + 1]
            ok_i = ccw(pi_xy[i], po_xy[j], pi_xy[i + 1]) > 0
            ok_o = ccw(po_xy[j], po_xy[j + 1], pi_xy[i]) > 0
            if step_inner and not ok_i and ok_o:
                step_inner = False
            elif not step_inner and not ok_o and ok_i:
                step_inner = True
        else:
            step_inner = i < a
        if step_inner:
            tris[n] = (ii[i], oo[j], ii[i + 1])
            i += 1
        else:
            tris[n] = (oo[j], oo[j + 1], ii[i])
            j += 1
    return tris


def _sorted_loop(ids, xy):
    """The boundary posts `ids` (k,) in counter-clockwise order from polar angle -pi."""
    return ids[np.argsort(np.arctan2(xy[:, 1], xy[:, 0]), kind="stable")]


def _wall_levels(cfg: SceneConfig, h: float) -> np.ndarray:
    """Depth fractions s in [0, 1] of the wall rings, spaced ~h apart in arc length."""
    s = np.linspace(0.0, 1.0, 4097)
    r = _wall_radius(cfg, s)
    seg = np.hypot(np.diff(r), np.diff(s) * cfg.pit_depth)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(2, int(math.ceil(arc[-1] / h)))
    return np.interp(np.linspace(0.0, arc[-1], n + 1), arc, s)


def _wall_radius(cfg: SceneConfig, s):
    """Nominal wall radius at depth fraction s: the rim radius receding by the undercut.

    An overhang (undercut >= 0) develops as a smoothstep over `undercut_lip` of the depth (a
    vertical lip, then the cave ceiling); a bowl (undercut < 0) has its depth fraction linear
    in r^2 down to `undercut_lip` (a paraboloid: steepest at the rim, slope 2 H R / (R^2 -
    R_f^2) for wall height H, rim and floor radii R, R_f; R_f = 0 is `crater_profile`'s bowl).
    """
    t = np.asarray(s) / cfg.undercut_lip
    r, u = cfg.pit_radius, cfg.pit_undercut
    if u >= 0:
        return r + u * _smoothstep(t)
    return np.sqrt(r * r - np.clip(t, 0.0, 1.0) * (r * r - (r + u) ** 2))


def _bowl_depth_fraction(cfg: SceneConfig, r_xy):
    """The inverse of `_wall_radius` on a bowl: depth fraction s at radius r_xy (clipped to
    [0, undercut_lip]); r_xy any shape, metres."""
    r, rf = cfg.pit_radius, cfg.floor_radius
    t = (r * r - np.clip(r_xy, rf, r) ** 2) / (r * r - rf * rf)
    return t * cfg.undercut_lip


def _far_faces(n_post: int, n: int, k: int, f: int) -> np.ndarray:
    """Triangles of the coarse far field around the fine square, free of T-junctions.

    Posts are ids ``iy * n_post + ix`` of the full fine lattice; the far field uses every
    k-th post and the fine square spans posts [n - f, n + f]. Coarse cells that share an edge
    with the fine square have that edge's k - 1 intermediate fine posts on their boundary and
    are fan-triangulated (k + 1 triangles) from a corner off that edge, so the seam shares
    every edge on both sides; other coarse cells get two triangles. Returns (m, 3) int64, CCW
    seen from +z.
    """
    if f == n:  # the fine square is the whole terrain
        return np.zeros((0, 3), np.int64)
    nc = (n_post - 1) // k  # coarse cells per side
    lo_c, hi_c = (n - f) // k, (n + f) // k  # the fine square in coarse cells: [lo_c, hi_c)
    cy, cx = np.mgrid[0:nc, 0:nc]
    in_fine = (cx >= lo_c) & (cx < hi_c) & (cy >= lo_c) & (cy < hi_c)
    inside_x, inside_y = (cx >= lo_c) & (cx < hi_c), (cy >= lo_c) & (cy < hi_c)
    side = ~in_fine & ((inside_x & ((cy == lo_c - 1) | (cy == hi_c))) |
                       (inside_y & ((cx == lo_c - 1) | (cx == hi_c))))
    plain = ~in_fine & ~side
    v00 = (cy[plain] * k) * n_post + cx[plain] * k
    v10, v01 = v00 + k, v00 + k * n_post
    v11 = v01 + k
    faces = [np.stack([v00, v10, v11], -1), np.stack([v00, v11, v01], -1)]

    def post(ix, iy):
        return iy * n_post + ix

    steps = np.arange(k + 1)
    a = np.arange(lo_c, hi_c) * k  # first fine post index of each side cell along the seam
    lo_p, hi_p = n - f, n + f
    # Each side: the fan vertex, then the cell's boundary CCW ending along the shared edge.
    polys = []
    # Below the square (shared edge = the cell's top): fan from bottom-left.
    bl = post(a, lo_p - k)
    top = post(a[:, None] + k - steps[None, :], lo_p)  # top edge right to left
    polys.append(np.column_stack([bl, post(a + k, lo_p - k), top]))
    # Above (shared edge = the cell's bottom): fan from top-right.
    tr = post(a + k, hi_p + k)
    bottom = post(a[:, None] + steps[None, :], hi_p)  # bottom edge left to right
    polys.append(np.column_stack([tr, post(a, hi_p + k), bottom]))
    # Left (shared edge = the cell's right): fan from top-left.
    tl = post(lo_p - k, a + k)
    right = post(lo_p, a[:, None] + steps[None, :])  # right edge bottom to top
    polys.append(np.column_stack([tl, post(lo_p - k, a), right]))
    # Right (shared edge = the cell's left): fan from bottom-right.
    br = post(hi_p + k, a)
    left = post(hi_p, a[:, None] + k - steps[None, :])  # left edge top to bottom
    polys.append(np.column_stack([br, post(hi_p + k, a + k), left]))
    for poly in polys:
        fan = np.stack([np.broadcast_to(poly[:, :1], (len(poly), k + 1)), poly[:, 1:-1],
                        poly[:, 2:]], -1)
        faces.append(fan.reshape(-1, 3))
    return np.concatenate(faces)


# ----------------------------------------------------------------------------- the builder


def make_scene(cfg: SceneConfig | None = None) -> Scene:
    """Build the scene mesh and metadata (host side, numpy; deterministic in ``cfg.seed``).

    Four parts, each from its own random stream: the terrain heightfield (DEM or plane,
    fractal roughness, craters, rocks, the funnel or raised rim), its mesh minus the pit, the
    pit's wall (rings of posts) and its floor (a local lattice with a rubble mound); zipper
    strips join them into one crack-free mesh.
    """
    cfg = (SceneConfig() if cfg is None else cfg).resolved()
    if not isinstance(cfg, SceneConfig):
        raise ValueError(f"cfg must be a SceneConfig, got {type(cfg).__name__}")
    dem = load_dem(cfg) if cfg.dem_path is not None else None
    rng_fractal, rng_craters, rng_rocks, rng_pit, rng_wall, rng_floor = (
        np.random.default_rng(s) for s in np.random.SeedSequence(cfg.seed).spawn(6))
    n_half, h, _, _ = cfg.lattice
    coords = (np.arange(2 * n_half + 1) - n_half) * h
    terrain, craters, rocks = _terrain_heightfield(cfg, dem, coords, rng_fractal, rng_craters,
                                                   rng_rocks)
    floor, *floor_part = _floor_mesh(cfg, terrain, rng_pit, rng_floor)
    mesh = _assemble(_terrain_mesh(cfg, terrain, coords), _wall_mesh(cfg, terrain, rng_wall),
                     floor_part)
    t = cfg.target_size / 2
    return Scene(mesh=mesh, config=cfg, pit_center=np.zeros(2), pit_radius=cfg.pit_radius,
                 pit_depth=cfg.pit_depth, floor_radius=cfg.floor_radius,
                 target_bounds=((-t, -t), (t, t)), craters=craters[:, :3].copy(),
                 rocks=rocks, terrain=terrain, floor=floor)


def _terrain_heightfield(cfg, dem, coords, rng_fractal, rng_craters, rng_rocks):
    """The terrain's posts: base (DEM or plane) + fractal + craters + rocks, levelled so the
    pit's rim averages z = 0, then the funnel (or raised rim) around the pit.
    Returns (Heightfield, craters (c, 4), rocks (k, 3))."""
    n_post, h = coords.size, cfg.lattice[1]
    half = cfg.terrain_size / 2
    z = np.zeros((n_post, n_post)) if dem is None else _resample_dem(*dem, coords)
    z += fractal_field(rng_fractal, z.shape, cfg.roughness_hurst, cfg.roughness_rms)
    craters = draw_craters(cfg, rng_craters)
    if len(craters):
        radius = craters[:, 2] / 2
        diam = craters[:, 2]
        ratio = craters[:, 3]
        z += _stamp(z.shape, -half, h, craters[:, 0], craters[:, 1], CRATER_EXTENT * radius,
                    lambda dist, i: diam[i, None, None] * crater_profile(
                        dist / radius[i, None, None], ratio[i, None, None], cfg.crater_rim_ratio))
    rocks = draw_rocks(cfg, rng_rocks)
    if len(rocks):
        rr = rocks[:, 2] / 2
        height = cfg.rock_height_ratio * rocks[:, 2]
        z += _stamp(z.shape, -half, h, rocks[:, 0], rocks[:, 1], rr,
                    lambda dist, i: height[i, None, None] * np.sqrt(
                        np.clip(1.0 - (dist / rr[i, None, None]) ** 2, 0.0, None)))
    terrain = Heightfield(lo=-half, h=h, z=z)  # z changes in place below: the same posts
    rim_theta = np.linspace(-np.pi, np.pi, 1440, endpoint=False)
    z -= terrain.sample(cfg.pit_radius * np.cos(rim_theta),
                        cfg.pit_radius * np.sin(rim_theta)).mean()
    r_xy = np.hypot(coords[None, :], coords[:, None])
    if cfg.funnel_depth > 0:
        # quadratic in the distance from the funnel's outer edge: flat where it meets the
        # terrain, steepest (2 depth / width) at the lip
        t = np.clip((cfg.pit_radius + cfg.funnel_width - r_xy) / cfg.funnel_width, 0.0, 1.0)
        z -= cfg.funnel_depth * t * t
    elif cfg.funnel_depth < 0:
        # a raised (ejecta) rim: -funnel_depth at the lip, decaying as r^-3 to 0 at the edge
        e3 = (1.0 + cfg.funnel_width / cfg.pit_radius) ** -3
        rho3 = np.maximum(r_xy / cfg.pit_radius, 1.0) ** -3
        z -= cfg.funnel_depth * np.maximum(rho3 - e3, 0.0) / (1.0 - e3)
    return terrain, craters, rocks


def _terrain_mesh(cfg, terrain, coords):
    """The terrain's triangles: fine cells around the target, coarse far field, and no cell
    with a corner closer than r_cut to the pit axis. Returns (verts (n, 3), faces (m, 3),
    rim_loop: the post ids around the hole)."""
    n_half, h, k_far, f_fine = cfg.lattice
    n_post = coords.size
    r_xy = np.hypot(coords[None, :], coords[:, None])
    r_cut = cfg.pit_radius + 0.75 * h
    near = r_xy < r_cut
    removed = near[:-1, :-1] | near[:-1, 1:] | near[1:, :-1] | near[1:, 1:]
    fine = np.zeros_like(removed)
    fine[n_half - f_fine:n_half + f_fine, n_half - f_fine:n_half + f_fine] = True
    faces = np.concatenate([_grid_faces(fine & ~removed),
                            _far_faces(n_post, n_half, k_far, f_fine)])
    gx, gy = np.meshgrid(coords, coords)
    verts = np.column_stack([gx.ravel(), gy.ravel(), terrain.z.ravel()])
    return verts, faces, _boundary_posts(removed)


def _wall_mesh(cfg, terrain, rng_wall):
    """The pit's wall: rings (levels x angles), the top ring on the terrain at the rim.
    Returns (verts (levels * angles, 3), faces (m, 3), ids (levels, angles))."""
    h = cfg.lattice[1]
    n_theta = max(24, int(math.ceil(2 * np.pi * cfg.outer_radius / h)))
    theta = -np.pi + 2 * np.pi * np.arange(n_theta) / n_theta
    s = _wall_levels(cfg, h)
    z_top = terrain.sample(cfg.pit_radius * np.cos(theta), cfg.pit_radius * np.sin(theta))
    noise = fractal_field(rng_wall, (s.size, n_theta), 0.7, cfg.wall_roughness)
    radius = _wall_radius(cfg, s)[:, None] + noise * np.sin(np.pi * s)[:, None]
    wz = z_top[None, :] + s[:, None] * (-cfg.pit_depth - z_top[None, :])
    verts = np.stack([radius * np.cos(theta), radius * np.sin(theta), wz], -1).reshape(-1, 3)
    ids = np.arange(s.size * n_theta).reshape(s.size, n_theta)
    k0, k1 = ids[:-1], np.roll(ids[:-1], -1, axis=1)
    l0, l1 = ids[1:], np.roll(ids[1:], -1, axis=1)
    faces = np.concatenate([np.stack([k0, k1, l0], -1).reshape(-1, 3),
                            np.stack([k1, l1, l0], -1).reshape(-1, 3)])
    return verts, faces, ids


def _floor_mesh(cfg, terrain, rng_pit, rng_floor):
    """The floor: a local lattice with a rubble mound, meshed where cells lie fully inside
    r_floor - 0.75 h. Returns (Heightfield, verts (n, 3), faces (m, 3), loop post ids)."""
    h = cfg.lattice[1]
    r_floor, z_floor = cfg.floor_radius, -cfg.pit_depth
    m_half = int(math.ceil(cfg.outer_radius / h)) + 1
    f_coords = np.arange(-m_half, m_half + 1) * h
    fx, fy = np.meshgrid(f_coords, f_coords)
    mound_r = cfg.mound_radius * r_floor
    mound_h = cfg.mound_height * cfg.pit_depth
    room = max(0.0, r_floor - 2 * h - mound_r)
    phi, rho = rng_pit.uniform(0, 2 * np.pi), room * math.sqrt(rng_pit.uniform(0, 1))
    dm = np.hypot(fx - rho * math.cos(phi), fy - rho * math.sin(phi))
    bell = np.where(dm < mound_r, 0.5 * (1 + np.cos(np.pi * np.minimum(dm / max(mound_r, 1e-12),
                                                                         1.0))), 0.0)
    fz = z_floor + mound_h * bell
    fz = fz + fractal_field(rng_floor, fz.shape, 0.7, 1.0) * (
        cfg.floor_roughness + 0.05 * mound_h * bell)
    f_r = np.hypot(fx, fy)
    if r_floor < cfg.pit_radius:
        # the bowl's nominal surface (not meshed here: these posts lie outside the floor's
        # cells), out to the lattice's edge beyond the crest so that bilinear samples inside
        # the rim never reach a floor post; z interpolates the rim height at the post's
        # azimuth down to the floor
        bowl = f_r > r_floor
        ang = np.arctan2(fy[bowl], fx[bowl])
        rim_z = terrain.sample(cfg.pit_radius * np.cos(ang), cfg.pit_radius * np.sin(ang))
        sb = _bowl_depth_fraction(cfg, f_r[bowl])
        fz[bowl] = rim_z + sb * (z_floor - rim_z)
    floor = Heightfield(lo=-m_half * h, h=h, z=fz)
    f_near = f_r <= r_floor - 0.75 * h
    kept = f_near[:-1, :-1] & f_near[:-1, 1:] & f_near[1:, :-1] & f_near[1:, 1:]
    verts = np.column_stack([fx.ravel(), fy.ravel(), fz.ravel()])
    return floor, verts, _grid_faces(kept), _boundary_posts(kept)


def _assemble(terrain_part, wall_part, floor_part) -> trimesh.Trimesh:
    """One mesh from the three parts ((verts, faces, rim loop), (verts, faces, ring ids),
    (verts, faces, edge loop)): offsets, zipper strips at the rim and the floor's edge, then
    unreferenced posts dropped. The part sizes go to ``metadata["skylight_jax"]``."""
    (t_verts, t_faces, rim_loop), (w_verts, w_faces, w_id) = terrain_part, wall_part
    f_verts, f_faces, floor_loop = floor_part
    off_w = t_verts.shape[0]
    off_f = off_w + w_verts.shape[0]
    top_ring = w_id[0] + off_w
    bottom_ring = w_id[-1] + off_w
    rim_ids = _sorted_loop(rim_loop, t_verts[rim_loop, :2])
    join_top = _zipper(top_ring, w_verts[w_id[0], :2], rim_ids, t_verts[rim_ids, :2])
    fl_ids = _sorted_loop(floor_loop, f_verts[floor_loop, :2])
    join_bottom = _zipper(fl_ids + off_f, f_verts[fl_ids, :2], bottom_ring,
                          w_verts[w_id[-1], :2])
    verts = np.concatenate([t_verts, w_verts, f_verts])
    for name, strip in (("rim", join_top), ("floor", join_bottom)):
        xy = verts[strip][:, :, :2]
        e1, e2 = xy[:, 1] - xy[:, 0], xy[:, 2] - xy[:, 0]
        if np.any(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] <= 0):  # internal invariant
            raise RuntimeError(f"the {name} join strip folded over; please report this config")
    faces = np.concatenate([t_faces, w_faces + off_w, join_top, f_faces + off_f, join_bottom])
    used = np.zeros(verts.shape[0], bool)
    used[faces.ravel()] = True
    remap = np.cumsum(used) - 1
    mesh = trimesh.Trimesh(vertices=verts[used], faces=remap[faces], process=False,
                           validate=False)
    mesh.metadata["skylight_jax"] = {"parts": {
        "terrain": int(t_faces.shape[0]), "wall": int(w_faces.shape[0]),
        "rim_join": int(join_top.shape[0]), "floor": int(f_faces.shape[0]),
        "floor_join": int(join_bottom.shape[0])}}
    return mesh
