"""Sweeps: shape-changing parameters as an outer loop, shape-preserving ones as one vmapped,
sharded batch.

- The outer loop (`sweep.outer_sweep`, ``skylight-jax sweep``) runs the whole experiment once per
  point of a parameter grid (voxel size, grid spacing, sensor resolution: anything that changes
  array shapes and so recompiles); it lives with the command line, which owns run directories.
- `sensitivity` (this module) evaluates many members of a shape-preserving family (LIDAR
  noise, dropout, pointing offsets, seeds) as one `jax.vmap` batch inside one jitted call,
  sharded over every device (`skylight_jax.core.runtime`).
- `lander_design_member_fn` (this module) scans and carves one lander design's flyover; the
  trade study (`skylight_jax.studies.trade`) runs designs of one frame count as such a batch.
"""

from __future__ import annotations

import dataclasses
import dataclasses as dc

import jax
import jax.numpy as jnp
import numpy as np

from skylight_jax.core import runtime
from skylight_jax.core.checks import NOISE_BOUNDS, SEED_MAX
from skylight_jax.core.errors import ConfigError
from skylight_jax.experiment import scenarios
from skylight_jax.raycast import caster
from skylight_jax.sensing import noise, sensors
from skylight_jax.voxels import traversal

# --------------------------------------------------------------------------- sensitivity

# Shape-preserving parameters of the vmapped batch: name -> (low, high, unit, meaning). The
# error magnitudes take their bounds from `checks.NOISE_BOUNDS` (as `noise.NoiseConfig` does).
_NB = NOISE_BOUNDS
BATCH_PARAMS = {
    "range_std": (*_NB["range_std"], "constant LIDAR range noise (std)"),
    "range_frac": (*_NB["range_frac"], "range-proportional LIDAR noise (std / range)"),
    "dropout": (*_NB["dropout"], "probability a LIDAR return is lost"),
    "pointing_std_deg": (*_NB["pointing_std_deg"], "random pan/tilt error per frame (std)"),
    "pan_offset_deg": (-30.0, 30.0, "deg", "systematic pan bias of every frame"),
    "tilt_offset_deg": (-30.0, 30.0, "deg", "systematic tilt bias of every frame"),
    "lander_pos_std": (*_NB["lander_pos_std"], "lander position error per frame (std)"),
    "lander_att_std_deg": (*_NB["lander_att_std_deg"], "lander attitude error per frame (std)"),
    "seed": (0, SEED_MAX, "", "random seed of the member"),
}


def batch_params(n: int, **values) -> dict[str, np.ndarray]:
    """A full parameter batch of `n` members: zeros, then the given columns (scalars or (n,)).

    Raises `errors.ConfigError` (a ValueError) naming a parameter that is unknown or out of
    its range.
    """
    if not (isinstance(n, int) and n >= 1):
        raise ConfigError(f"batch size must be an integer >= 1, got {n!r}")
    out = {}
    for name, (lo, hi, _, _) in BATCH_PARAMS.items():
        v = np.broadcast_to(np.asarray(values.pop(name, 0), np.float64), (n,))
        if not np.all(np.isfinite(v)) or np.any(v < lo) or np.any(v > hi):
            raise ConfigError(f"sensitivity parameter {name} must be in [{lo}, {hi}], got "
                             f"{v.min()}..{v.max()}")
        out[name] = v.astype(np.int32 if name == "seed" else np.float32)
    if values:
        raise ConfigError(f"unknown sensitivity parameter {sorted(values)[0]!r}; allowed: "
                         f"{', '.join(BATCH_PARAMS)}")
    return out


def _observe(params, key, bvh, poses, spec, scan_fn, *, lander: bool, frames_per_step: int):
    """Simulate one source's frames with pointing/pose errors and LIDAR noise; the model
    places every return along the *commanded* ray (the error the robot does not know).

    bvh: a `caster.Bvh` (the JAX kernel casts `frames_per_step` frames at a time, static)
    or an `EmbreeScene` / `WarpScene` (all frames in one backend call)."""


    k_point, k_pose, k_lidar = jax.random.split(key, 3)
    actual = poses._replace(pan=poses.pan + jnp.deg2rad(params["pan_offset_deg"]),
                            tilt=poses.tilt + jnp.deg2rad(params["tilt_offset_deg"]))
    actual = noise.perturb_pointing(k_point, actual, jnp.deg2rad(params["pointing_std_deg"]))
    if lander:
        actual = noise.lander_pose_error(k_pose, actual, params["lander_pos_std"],
                                         jnp.deg2rad(params["lander_att_std_deg"]))
    if caster.one_call_scene(bvh):
        # Every frame (and, under vmap, every member) reaches Embree or Warp in one call.
        scans = jax.vmap(lambda p: scan_fn(bvh, p))(actual)
    else:
        scans = jax.lax.map(lambda p: scan_fn(bvh, p), actual, batch_size=frames_per_step)
    commanded = jax.vmap(sensors.ray_directions, in_axes=(0, None))(poses, spec)
    rng = jnp.where(scans.valid, scans.range, 0.0)
    origins = jnp.broadcast_to(poses.position[:, None, :], commanded.shape)
    points = origins + commanded * rng[..., None]
    keys = jax.random.split(k_lidar, poses.pan.shape[0])
    points, valid = jax.vmap(noise.apply_lidar_noise, in_axes=(0, 0, 0, 0, None, None, None))(
        keys, origins, points, scans.valid, params["range_std"], params["range_frac"],
        params["dropout"])
    return points.reshape(-1, 3), valid.reshape(-1)


_MEMBER_FNS: dict = {}
# Parameters that move the sensor (and so need every member to cast its own rays); a batch in
# which all of them are zero shares one cast of the run's poses (`lidar_member_fn`).
POSE_PARAMS = ("pointing_std_deg", "pan_offset_deg", "tilt_offset_deg", "lander_pos_std",
               "lander_att_std_deg")


def _stats(occ, truth, near_truth):
    """Integer counts (exact whatever the sharding; ratios are taken on the host)."""


    occupied, false = traversal.false_occupied_counts(occ, near_truth)
    return {"covered": jnp.sum((occ == traversal.OCCUPIED) & truth, dtype=jnp.int32),
            "occupied": occupied, "false_occupied": false}


def lidar_member_fn(grid):
    """The member function of a batch that varies only LIDAR errors and seeds, cached.

    ``f(params, truth, near_truth, lander_scan, rover_scan, informed_scan)`` with each scan
    an ``(origins, points, valid)`` of the run's frames, cast once for the whole batch; the
    member only perturbs returns (`noise.apply_lidar_noise`) and bins them. Same outputs as
    `member_fn` (other random draws of the same noise).
    """
    key = ("lidar", grid)
    if key in _MEMBER_FNS:
        return _MEMBER_FNS[key]


    def observe(params, k, scan):
        o, p, v = scan
        p, v = noise.apply_lidar_noise(k, o, p, v, params["range_std"], params["range_frac"],
                                       params["dropout"])
        return traversal.occupancy_jit(grid, p, v)

    def f(params, truth, near_truth, lander_scan, rover_scan, informed_scan):
        k_l, k_r, k_i = jax.random.split(jax.random.PRNGKey(params["seed"]), 3)
        occ_l = observe(params, k_l, lander_scan)
        occ_r = observe(params, k_r, rover_scan)
        occ_i = observe(params, k_i, informed_scan)
        return {name: _stats(occ, truth, near_truth) for name, occ in (
            ("lander", occ_l), ("rover", occ_r), ("combined", jnp.maximum(occ_l, occ_i)))}

    _MEMBER_FNS[key] = f
    return f


def member_fn(grid, lander_spec, rover_spec, *, ray_lanes: int | None = None):
    """The single-member sensitivity function for static (grid, specs), cached.

    ``f(params, bvh, truth, near_truth, lander_poses, rover_poses, informed_poses)`` ->
    ``{"lander" | "rover" | "combined": {"covered", "occupied", "false_occupied"}}`` of ()
    int32 voxel counts: truth voxels OCCUPIED in the model, OCCUPIED voxels, and OCCUPIED
    voxels not within one voxel of the truth. Pure JAX: vmap it over a batch of `params`
    (see `batch_params`); `sensitivity` turns the counts into rates.

    bvh: a `caster.Bvh` (the JAX kernel, any backend), an `EmbreeScene` (Embree through a
    host callback; for programs run on the CPU) or a `WarpScene` (Warp, CUDA or CPU).
    ray_lanes (static): the JAX kernel's rays in flight per member, as whole frames
    (default: the execution policy's `ray_lanes`); results do not depend on it.
    """

    lanes = caster.default_chunk_size() if ray_lanes is None else int(ray_lanes)
    key = (grid, lander_spec, rover_spec, lanes)
    if key in _MEMBER_FNS:
        return _MEMBER_FNS[key]




    # noise is applied by _observe with traced magnitudes; the scanners are noise-free
    clean = {"range_noise_std": 0.0, "dropout": 0.0}
    scan_l = sensors.make_scanner(dc.replace(lander_spec, **clean), chunk_size=lanes)
    scan_r = sensors.make_scanner(dc.replace(rover_spec, **clean), chunk_size=lanes)
    # Frames cast together by the JAX kernel: as many as fill the lanes (one on the CPU at
    # the paper's resolutions, many on an accelerator).
    fl = max(1, lanes // lander_spec.n_rays)
    fr = max(1, lanes // rover_spec.n_rays)

    def f(params, bvh, truth, near_truth, lander_poses, rover_poses, informed_poses):
        k_l, k_r, k_i = jax.random.split(jax.random.PRNGKey(params["seed"]), 3)
        occ_l = traversal.occupancy_jit(grid, *_observe(params, k_l, bvh, lander_poses, lander_spec,
                                                     scan_l, lander=True, frames_per_step=fl))
        occ_r = traversal.occupancy_jit(grid, *_observe(params, k_r, bvh, rover_poses, rover_spec,
                                                     scan_r, lander=False, frames_per_step=fr))
        occ_i = traversal.occupancy_jit(
            grid, *_observe(params, k_i, bvh, informed_poses, rover_spec,
                            scan_r, lander=False, frames_per_step=fr))
        return {name: _stats(occ, truth, near_truth) for name, occ in (
            ("lander", occ_l), ("rover", occ_r), ("combined", jnp.maximum(occ_l, occ_i)))}

    _MEMBER_FNS[key] = f
    return f


def lander_design_member_fn(grid, spec, *, ray_lanes: int | None = None,
                            carve_chunk: int | None = None):
    """The single-design function of a lander trade batch for static (grid, spec), cached.

    ``f(member, bvh, truth) -> {"model": (nx, ny, nz) uint8, "covered": () int32,
    "occupied": () int32, "overflow": () bool}``: the lander model of one flyover, the truth
    voxels OCCUPIED in it and its OCCUPIED voxels. member: {"position": (m, 3), "pan": (m,),
    "tilt": (m,) radians, "frame_valid": (m,) bool}; frames with frame_valid False are padding
    (copies of a real frame) whose rays add nothing, so designs with different frame counts
    share one shape. bvh: a `bvh.Bvh` (the JAX kernel), an `embree.EmbreeScene` (Embree
    through a host callback, CPU programs) or a `warp.WarpScene` (Warp, CUDA or CPU). A
    noisy spec needs member["key"]: (m, 2) one PRNG key a frame. Pure JAX: vmap it over
    designs (`batch_fn`); results equal `scenarios.run_lander_only` of each design (with the
    keys `trade._padded_members` gives).
    """

    lanes = caster.default_chunk_size() if ray_lanes is None else int(ray_lanes)
    chunk = runtime.policy().carve_chunk if carve_chunk is None else int(carve_chunk)
    key = ("design", grid, spec, lanes, chunk)
    if key in _MEMBER_FNS:
        return _MEMBER_FNS[key]


    scan_fn = sensors.make_scanner(spec, chunk_size=lanes)
    per_step = max(1, lanes // spec.n_rays)

    def f(member, bvh, truth):
        poses = sensors.Pose(member["position"], member["pan"], member["tilt"],
                             jnp.zeros_like(member["pan"]))
        if spec.noisy:  # frame i scans with member["key"][i]
            xs, one = (poses, member["key"]), lambda pk: scan_fn(bvh, *pk)
        else:
            xs, one = poses, lambda p: scan_fn(bvh, p)
        if caster.one_call_scene(bvh):
            scans = jax.vmap(one)(xs)
        else:
            scans = jax.lax.map(one, xs, batch_size=per_step)
        valid = scans.valid & member["frame_valid"][:, None]
        model, overflow = traversal.carve_jit(grid, scans.origins.reshape(-1, 3),
                                           scans.points.reshape(-1, 3), None,
                                           valid.reshape(-1), chunk_size=chunk)
        occ = model == traversal.OCCUPIED
        return {"model": model, "covered": jnp.sum(occ & truth, dtype=jnp.int32),
                "occupied": jnp.sum(occ, dtype=jnp.int32), "overflow": overflow}

    _MEMBER_FNS[key] = f
    return f


_BATCH_FNS: dict = {}


def batch_fn(f, n_static: int = 6, members_per_step: int = 8, mesh=None):
    """vmap of a member function over its params, `members_per_step` members at a time
    (`lax.map` with a batch size bounds the memory of large batches).

    mesh: None, or a 1-D mesh over which the batch is split explicitly (`jax.shard_map`, the
    static inputs replicated): every device then runs its own members start to end. Needed
    when members call the host (an Embree scene): under automatic partitioning a callback
    runs on one device only and the others wait for it in collectives."""

    key = (f, n_static, members_per_step, mesh)
    if key not in _BATCH_FNS:
        def batch(params, *static):
            return jax.lax.map(lambda p: f(p, *static), params, batch_size=members_per_step)

        if mesh is not None:
            batch = runtime.split_map(batch, mesh, (True,) + (False,) * n_static)
        _BATCH_FNS[key] = batch
    return _BATCH_FNS[key]


_batch_fn = batch_fn  # the earlier private name (experiments/bench_raycast.py uses it)


def _thin(pose, max_frames):
    m = int(np.shape(pose.pan)[0])
    if max_frames is None or m <= max_frames:
        return pose
    idx = np.unique(np.linspace(0, m - 1, max_frames).round().astype(int))
    return type(pose)(*(np.asarray(x)[idx] for x in pose))


def sensitivity_inputs(results, max_frames: int | None = None):
    """The static inputs of a sensitivity batch, taken from a run's `Results` artifacts.

    max_frames: keep at most this many frames of each source, evenly spaced along it (a
    cheaper, coarser study; None keeps every frame).
    """


    art = results.artifacts
    if not art:
        raise ValueError("sensitivity needs a Results from runner.run (with artifacts)")

    if max_frames is not None and not (isinstance(max_frames, int) and max_frames >= 1):
        raise ValueError(f"max_frames must be an integer >= 1 or None, got {max_frames!r}")

    def pose(p):
        p = _thin(p, max_frames)
        return type(p)(*(jnp.asarray(np.asarray(x), jnp.float32) for x in p))

    truth = np.asarray(art["truth"], bool)
    near = np.asarray(traversal.dilate(truth, 1), bool)
    return {
        "grid": art["grid"], "lander_spec": results.config.lander_lidar,
        "rover_spec": results.config.rover_lidar,
        "arrays": (art["bvh"], jnp.asarray(truth), jnp.asarray(near),
                   pose(art["lander"].mission["lander"].poses),
                   pose(art["rover"].mission["rover"].poses),
                   pose(art["plan"].views)),
    }


def _shared_scans(results, inp):
    """The run's frames cast once (the run's backend), as jax (origins, points, valid)."""


    cfg = results.config
    bvh = results.artifacts["bvh"]
    out = []
    for pose, spec in zip(inp["arrays"][3:], (cfg.lander_lidar, cfg.rover_lidar,
                                               cfg.rover_lidar), strict=True):
        o, p, v = scenarios.scan_frames(bvh, pose, dataclasses.replace(
            spec, range_noise_std=0.0, dropout=0.0), backend=cfg.backend)
        out.append((jnp.asarray(o), jnp.asarray(p), jnp.asarray(v)))
    return tuple(out)


def member_and_inputs(results, params, *, max_frames=None, shared_cast=True, backend=None):
    """The single-member function of a batch and its static inputs: ``f(member, *static)``.

    A batch in which no member moves the sensors (see `sensitivity`) gets `lidar_member_fn`
    over the run's frames cast once; any other gets `member_fn`, which casts per member, with
    the BVH (JAX kernel) or its Embree scene (host callback) as the first static input, as
    `backend` resolves (None: the run's ``config.backend``; 'auto': Embree on the CPU when
    embreex is installed, else the JAX kernel).
    """

    inp = sensitivity_inputs(results, max_frames)
    if shared_cast and not any(np.any(np.asarray(params[k]) != 0) for k in POSE_PARAMS):
        return lidar_member_fn(inp["grid"]), inp["arrays"][1:3] + _shared_scans(results, inp)
    arrays = inp["arrays"]
    chosen = caster.resolve_backend(results.config.backend if backend is None else backend)
    arrays = (caster.jit_scene(arrays[0], chosen),) + arrays[1:]
    return member_fn(inp["grid"], inp["lander_spec"], inp["rover_spec"]), arrays


def sensitivity(results, params: dict[str, np.ndarray], *, mesh=None, sharded=True,
                max_frames: int | None = None, shared_cast: bool = True,
                backend: str | None = None):
    """Evaluate a batch of error settings on a run's planned poses: one vmapped jitted call.

    results: `experiment.run` output (its scene, BVH, truth and the lander, naive-rover and
    informed-rover poses are reused; nothing is re-planned). params: `batch_params(...)`.
    sharded: shard the batch over every device (`runtime.sharded_map`); False runs it on one.
    max_frames: see `sensitivity_inputs`.
    shared_cast: when no member moves the sensors (every `POSE_PARAMS` column is zero), cast
      the run's frames once and let members only perturb and bin the returns; False forces
      every member to cast its own rays.
    backend: how members cast their own rays: 'jax' (the BVH kernel, any device), 'embree'
      (Embree through a host callback, `embree_backend`: for CPU programs; every device of a
      sharded batch calls back for its members) or 'auto' (Embree on the CPU when embreex is
      installed); None takes the run's ``config.backend``. Same results within the ray
      casting tolerance (`caster.cast_rays`).
    Returns dict of (b,) numpy arrays, case in lander, rover, combined: ``<case>_coverage``,
    ``<case>_false_occupied`` (OCCUPIED voxels farther than one voxel from the truth),
    ``<case>_precision`` (OCCUPIED voxels that are truth voxels: tolerance 0, 1.0 for none),
    ``<case>_f_score`` (`traversal.f_score` of coverage and that precision), all float64
    fractions, and ``<case>_occupied`` (voxel counts). Range noise smears returns into the
    truth's neighbours: coverage can rise with it while the false-occupied share stays 0;
    the precision and the F-score show the cost.
    """

    f, static = member_and_inputs(results, params, max_frames=max_frames,
                                  shared_cast=shared_cast, backend=backend)
    if sharded:
        mesh = runtime.batch_mesh() if mesh is None else mesh
        # Members that call Embree or Warp are split over the devices explicitly.
        host_calls = caster.one_call_scene(static[0])
        batch = batch_fn(f, len(static), mesh=mesh if host_calls else None)
        counts = runtime.sharded_map(batch, params, mesh=mesh, static=static)
    else:
        batch = batch_fn(f, len(static))

        counts = runtime.run_batch(batch, jax.tree_util.tree_map(np.asarray, params), *static)
        counts = jax.tree_util.tree_map(np.asarray, counts)
    n_truth = int(np.asarray(results.artifacts["truth"]).sum())
    out = {}
    for name, c in counts.items():
        out[f"{name}_coverage"] = c["covered"] / max(n_truth, 1)
        out[f"{name}_false_occupied"] = traversal.false_occupied_share(c["false_occupied"],
                                                                    c["occupied"])
        # tolerance 0: an OCCUPIED voxel that is not a truth voxel is wrong
        out[f"{name}_precision"] = 1.0 - traversal.false_occupied_share(
            c["occupied"] - c["covered"], c["occupied"])
        out[f"{name}_f_score"] = traversal.f_score(out[f"{name}_coverage"],
                                                out[f"{name}_precision"])
        out[f"{name}_occupied"] = c["occupied"]
    return out
