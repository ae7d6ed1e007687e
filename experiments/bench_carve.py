"""Benchmark: JAX carving vs OctoMap's insertPointCloud on the same rays at 0.5 m.

Prints, for a lander pass and a rover pass of the paper scene: rays/s and voxel steps/s of
`traversal.carve` and of ``octomap.OcTree(0.5).insertPointCloud`` (one call per frame, the same
rays), and their ratio; then carves a ~40 million-voxel grid (0.25 m over the target area and
the pit) in a fresh subprocess and prints its peak RSS.

Voxel steps are counted with the JAX traversal itself (a counting reduction over
`traversal.traverse_batch`): the voxels each ray visits inside the grid until it stops at an
OCCUPIED voxel. OctoMap has no bounded grid and walks every beam from the sensor, so for the
lander (sensor hundreds of metres up) it does more steps than the clipped JAX walk; both its
own step count (estimated as the L1 length of each beam in voxels) and the rays/s of the same
rays are printed so the comparison can be read either way.

Rays come from `generate.make_scene` + `sensors.scan_many` when those modules exist, otherwise
from a synthetic scene (heightfield terrain with a 30 m radius, 40 m deep cylindrical pit, ray
cast with Embree through trimesh).

Usage: .venv/bin/python experiments/bench_carve.py [--frames-lander 24] [--frames-rover 16]
       [--repeats 3] [--skip-big] [--big-only] [--json]

--json: JAX carving only (no OctoMap, no 0.25 m grid), one JSON line: per pass the rays,
voxel steps and best-of-repeats seconds on one device and on all devices, and the peak RSS.
It uses only API that older trees of the package also have, so the same command times a
checkout before a refactor (``PYTHONPATH=/path/to/old/tree``) and after it.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from skylight_jax.core import runtime
from skylight_jax.raycast.bvh import build_bvh
from skylight_jax.voxels import traversal
from skylight_jax.voxels.grid import VoxelGrid

try:  # the execution policy (older trees: traversal.default_chunk_size)
    from skylight_jax.core import runtime

    def carve_chunk() -> int:
        return runtime.policy().carve_chunk
except ImportError:  # pragma: no cover - an older tree
    def carve_chunk() -> int:
        return traversal.default_chunk_size()

runtime.use_host_cores()  # before JAX starts: every core a host device (carve uses them all)

PIT_RADIUS = 30.0  # section 4.1: 30 m radius, about 40 m deep, 100 m square target area
PIT_DEPTH = 40.0
TARGET = 100.0


# --------------------------------------------------------------------------------------------
# scene and rays


def _synthetic_mesh(size=300.0, spacing=1.0):
    """Heightfield terrain (gentle undulation) with a near-vertical cylindrical pit."""
    import trimesh

    n = int(size / spacing) + 1
    xs = np.linspace(-size / 2, size / 2, n)
    x, y = np.meshgrid(xs, xs, indexing="ij")
    r = np.hypot(x, y)
    z = 0.6 * np.sin(x / 17.0) * np.cos(y / 23.0)
    wall = np.clip((r - PIT_RADIUS) / spacing, 0.0, 1.0)  # one cell wide wall
    z = np.where(r < PIT_RADIUS + spacing, -PIT_DEPTH + wall * (PIT_DEPTH + z), z)
    verts = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                            np.stack([a, c, d], -1).reshape(-1, 3)])
    return trimesh.Trimesh(verts, faces, process=False)


def _frame_dirs(position, target, fov_deg, res):
    f = target - position
    f = f / np.linalg.norm(f)
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, f)
    half = np.tan(np.radians(fov_deg) / 2)
    u = np.linspace(-half, half, res)
    uu, vv = np.meshgrid(u, u[::-1])
    d = f + uu[..., None] * right + vv[..., None] * up
    return (d / np.linalg.norm(d, axis=-1, keepdims=True)).reshape(-1, 3)


def _synthetic_passes(n_lander, n_rover, res=128):
    """Lander frames along a glide slope over the pit, rover frames around the keep-out ring."""
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    mesh = _synthetic_mesh()
    caster = RayMeshIntersector(mesh)
    rng = np.random.default_rng(0)

    def cast(position, dirs, max_range):
        origins = np.broadcast_to(position, dirs.shape).astype(np.float64)
        locs, ray_idx, _ = caster.intersects_location(origins, dirs, multiple_hits=False)
        points = origins.copy()
        valid = np.zeros(len(dirs), bool)
        dist = np.linalg.norm(locs - origins[ray_idx], axis=1)
        ok = dist <= max_range
        points[ray_idx[ok]] = locs[ok]
        valid[ray_idx[ok]] = True
        return origins.astype(np.float32), points.astype(np.float32), valid

    lander = []
    for k in range(n_lander):  # section 4.3: glide from ~450 m to ~150 m, looking forward/sides
        s = k / max(n_lander - 1, 1)
        pos = np.array([-500.0 + 420.0 * s, 0.0, 450.0 - 300.0 * s])
        target = np.array([*rng.uniform(-35, 35, 2), -20.0 * rng.random()])
        lander.append(cast(pos, _frame_dirs(pos, target, 15.0, res), 1000.0))
    rover = []
    for k in range(n_rover):  # section 4.4: 1.5 m mast on the keep-out ring, facing the pit
        ang = 2 * np.pi * k / n_rover
        pos = np.array([40.0 * np.cos(ang), 40.0 * np.sin(ang), 1.5])
        target = np.array([-10.0 * np.cos(ang), -10.0 * np.sin(ang), -25.0])
        rover.append(cast(pos, _frame_dirs(pos, target, 45.0, res), 200.0))
    return lander, rover, "synthetic heightfield + cylindrical pit (Embree)"


def _real_passes(n_lander, n_rover):
    """Frames of the paper scene: the lander flyover and the naive rover path (sections 4.3,
    4.4), evenly subsampled, scanned with the project's lidar models."""
    from skylight_jax.missions import trajectories
    from skylight_jax.scene import generate
    from skylight_jax.sensing import sensors
    from skylight_jax.voxels import truth

    sc = generate.make_scene(generate.SceneConfig())
    bvh = build_bvh(np.asarray(sc.mesh.vertices), np.asarray(sc.mesh.faces))
    lander = trajectories.lander_flyover(sc)
    rover = trajectories.naive_rover_path(sc, sensors.ROVER_LIDAR, lander.landing_site[:2])
    out = []
    for poses, spec, n in ((lander.poses, sensors.LANDER_LIDAR, n_lander),
                           (rover.poses, sensors.ROVER_LIDAR, n_rover)):
        m = poses.pan.shape[0]
        sel = np.unique(np.linspace(0, m - 1, min(n, m)).round().astype(int))
        sub = jax.tree_util.tree_map(lambda x, s=sel: jnp.asarray(x)[s], poses)
        scan = sensors.scan_many(bvh, sub, spec)
        out.append([(np.asarray(scan.origins[i]).reshape(-1, 3),
                     np.asarray(scan.points[i]).reshape(-1, 3),
                     np.asarray(scan.valid[i]).reshape(-1)) for i in range(len(sel))])
    grids = {v: truth.default_grid(sc, v) for v in (0.5, 0.25)}
    return out[0], out[1], "skylight_jax scene + missions + sensors.scan_many", grids


def passes(n_lander, n_rover):
    try:
        return _real_passes(n_lander, n_rover)
    except (ImportError, AttributeError) as err:
        print(f"# scene/sensors/missions not usable ({err!r}); using the synthetic scene")
        lander, rover, source = _synthetic_passes(n_lander, n_rover)
        return lander, rover, source, {v: target_grid(v) for v in (0.5, 0.25)}


def target_grid(voxel_size):
    """The target area (100 m square) and the pit, from below the floor to above the rim."""
    half = TARGET / 2
    return VoxelGrid.covering((-half, -half, -PIT_DEPTH - 2.0), (half, half, 6.0), voxel_size)


# --------------------------------------------------------------------------------------------
# measurements


def _count_until_occupied(n, visit):
    return n + 1, visit.state == traversal.OCCUPIED


_count_jit = jax.jit(
    lambda grid, o, d, occ: traversal.traverse_batch(grid, o, d, 1.0, _count_until_occupied,
                                                  jnp.int32(0), model=occ, chunk_size=8192)[0],
    static_argnums=0)


def voxel_steps(grid, origins, points, valid):
    """Voxels the carving walk visits (inside the grid, up to the first OCCUPIED voxel)."""
    occ = traversal.occupancy(grid, points, valid)
    d = np.where(valid[:, None], points - origins, 0.0).astype(np.float32)
    return int(jnp.sum(_count_jit(grid, origins, d, occ)))


def octomap_steps(origins, points, valid, voxel_size):
    """OctoMap's own walk length: L1 beam length in voxels (it is not clipped to a grid)."""
    d = np.abs(points[valid] - origins[valid]) / voxel_size
    return int(np.sum(np.ceil(d)))


def time_jax(grid, origins, points, valid, repeats, devices=None):
    def once():
        return traversal.carve(grid, origins, points, valid=valid, devices=devices)

    once().block_until_ready()  # compile
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        once().block_until_ready()
        best = min(best, time.perf_counter() - t)
    return best


def time_octomap(frames, voxel_size, repeats):
    import octomap

    best = np.inf
    for _ in range(repeats):
        tree = octomap.OcTree(voxel_size)
        t = time.perf_counter()
        for o, p, v in frames:
            tree.insertPointCloud(p[v].astype(np.float64), o[0].astype(np.float64),
                                  maxrange=-1.0)
        best = min(best, time.perf_counter() - t)
        if best > 20.0:  # the lander's long beams: one run is enough to time
            break
    return best, tree


def agreement(tree, model, grid, n_sample=5000, seed=0):
    """Share of sampled JAX EMPTY / OCCUPIED voxels that OctoMap also holds free / occupied
    (a check that both did the same work; OctoMap's log-odds can flip a few voxels)."""
    import octomap

    rng = np.random.default_rng(seed)
    out = {}
    for state, want in ((traversal.EMPTY, False), (traversal.OCCUPIED, True)):
        ijk = np.argwhere(model == state)
        if len(ijk) == 0:
            out[state] = float("nan")
            continue
        ijk = ijk[rng.choice(len(ijk), min(n_sample, len(ijk)), replace=False)]
        agree = 0
        for c in grid.voxel_centers(ijk.astype(np.float64)):
            try:
                agree += tree.isNodeOccupied(tree.search(c)) == want
            except octomap.NullPointerException:
                pass
        out[state] = agree / len(ijk)
    return out


def bench_pass(name, frames, grid, repeats):
    origins = np.concatenate([f[0] for f in frames])
    points = np.concatenate([f[1] for f in frames])
    valid = np.concatenate([f[2] for f in frames])
    n = len(origins)
    steps = voxel_steps(grid, origins, points, valid)
    t_jax1 = time_jax(grid, origins, points, valid, repeats, devices=1)
    t_jax = time_jax(grid, origins, points, valid, repeats)  # every local device
    t_oct, tree = time_octomap(frames, grid.voxel_size, repeats)
    o_steps = octomap_steps(origins, points, valid, grid.voxel_size)
    model = np.asarray(traversal.carve(grid, origins, points, valid=valid))
    same = bool(np.array_equal(model, np.asarray(traversal.carve(grid, origins, points,
                                                              valid=valid, devices=1))))
    return dict(name=name, frames=len(frames), rays=n, valid=int(valid.sum()), steps=steps,
                t_jax=t_jax, t_jax1=t_jax1, t_oct=t_oct, same=same, octomap_own_steps=o_steps,
                agree=agreement(tree, model, grid))


def big_grid_run(n_lander, n_rover):
    """Carve both passes into the 0.25 m grid; returns a JSON line with time and peak RSS."""
    lander, rover, source, grids = passes(n_lander, n_rover)
    frames = lander + rover
    origins = np.concatenate([f[0] for f in frames])
    points = np.concatenate([f[1] for f in frames])
    valid = np.concatenate([f[2] for f in frames])
    # The 0.25 m truth grid over the target area and the pit, extended upward to 40 M voxels.
    g = grids[0.25]
    nz = max(g.shape[2], -(-40_000_000 // (g.shape[0] * g.shape[1])))
    grid = VoxelGrid(g.origin, g.voxel_size, (g.shape[0], g.shape[1], nz))
    t = time.perf_counter()
    model = np.asarray(traversal.carve(grid, origins, points, valid=valid))
    dt = time.perf_counter() - t
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB
    counts = np.bincount(model.ravel(), minlength=3)
    print(json.dumps(dict(shape=grid.shape, voxels=grid.size, rays=len(origins), seconds=dt,
                          peak_rss_gib=rss, empty=int(counts[1]), occupied=int(counts[2]),
                          chunk=carve_chunk(), source=source)))


def json_line(n_lander, n_rover, repeats):
    """JAX carving of both passes, one device and all devices: prints one JSON line."""
    lander, rover, source, grids = passes(n_lander, n_rover)
    grid = grids[0.5]
    out = dict(bench="carve", platform=jax.default_backend(), devices=len(jax.local_devices()),
               chunk=carve_chunk(), grid=list(grid.shape), source=source)
    for name, frames in (("lander", lander), ("rover", rover)):
        o, p, v = (np.concatenate([f[i] for f in frames]) for i in range(3))
        steps = voxel_steps(grid, o, p, v)
        t1 = time_jax(grid, o, p, v, repeats, devices=1)
        tn = time_jax(grid, o, p, v, repeats)
        out[name] = dict(rays=len(o), steps=steps, s_1dev=round(t1, 4), s_all=round(tn, 4),
                         steps_per_s_1dev=round(steps / t1), steps_per_s_all=round(steps / tn))
    out["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    out["load_average"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out), flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames-lander", type=int, default=24)
    ap.add_argument("--frames-rover", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--skip-big", action="store_true")
    ap.add_argument("--big-only", action="store_true")
    ap.add_argument("--json", action="store_true",
                    help="JAX carving only, one JSON line (see the module docstring)")
    args = ap.parse_args(argv)
    if args.big_only:
        big_grid_run(args.frames_lander, args.frames_rover)
        return
    if args.json:
        json_line(args.frames_lander, args.frames_rover, args.repeats)
        return
    n_dev = len(jax.local_devices())
    print(f"# machine: {jax.devices()[0].platform}, {os.cpu_count()} cores, {n_dev} JAX "
          f"device(s), jax {jax.__version__}, load average {os.getloadavg()[0]:.2f}")
    lander, rover, source, grids = passes(args.frames_lander, args.frames_rover)
    grid = grids[0.5]
    print(f"# rays from: {source}; grid {grid.shape} = {grid.size:,} voxels at 0.5 m; "
          f"best of {args.repeats}")
    hdr = (f"{'pass':8s} {'frames':>6s} {'rays':>8s} {'steps':>11s} {'jax1 s':>8s} "
           f"{'ratio1':>6s} {'jax s':>8s} "
           f"{'jax rays/s':>11s} {'jax steps/s':>12s} {'octo s':>8s} {'octo rays/s':>11s} "
           f"{'octo steps/s':>12s} {'ratio':>6s} {'octo own steps/s':>16s}")
    print(hdr)
    agree = []
    for name, frames in (("lander", lander), ("rover", rover)):
        r = bench_pass(name, frames, grid, args.repeats)
        print(f"{name:8s} {r['frames']:6d} {r['rays']:8d} {r['steps']:11,d} {r['t_jax1']:8.3f} "
              f"{r['t_oct'] / r['t_jax1']:6.1f} {r['t_jax']:8.3f} "
              f"{r['rays'] / r['t_jax']:11.3g} {r['steps'] / r['t_jax']:12.3g} "
              f"{r['t_oct']:8.3f} {r['rays'] / r['t_oct']:11.3g} "
              f"{r['steps'] / r['t_oct']:12.3g} {r['t_oct'] / r['t_jax']:6.1f} "
              f"{r['octomap_own_steps'] / r['t_oct']:16.3g}")
        agree.append(f"{name}: {n_dev}-device model identical to the 1-device model: "
                     f"{r['same']}")
        agree.append(f"{name}: OctoMap agrees on {100 * r['agree'][traversal.EMPTY]:.1f} % of "
                     f"sampled EMPTY and {100 * r['agree'][traversal.OCCUPIED]:.1f} % of sampled "
                     f"OCCUPIED voxels")
    print(f"# jax1 / ratio1: one JAX device (one core); jax / ratio: all {n_dev} device(s). "
          "ratio = OctoMap time / JAX time for the same rays (same steps/s basis; OctoMap is "
          "single-threaded); 'octo own steps/s' counts OctoMap's unclipped beams")
    for line in agree:
        print(f"# {line}")
    if not args.skip_big:
        cmd = [sys.executable, __file__, "--big-only", "--frames-lander",
               str(args.frames_lander), "--frames-rover", str(args.frames_rover)]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True)
        big = json.loads(out.stdout.strip().splitlines()[-1])
        print(f"# 0.25 m grid {tuple(big['shape'])} = {big['voxels'] / 1e6:.1f} M voxels, "
              f"{big['rays']:,} rays: {big['seconds']:.2f} s (incl. compile), "
              f"peak RSS {big['peak_rss_gib']:.2f} GiB (target <= 4 GiB), chunk {big['chunk']}")


if __name__ == "__main__":
    main()
