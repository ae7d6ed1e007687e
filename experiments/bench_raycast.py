"""Ray-casting benchmark on the paper scene: JAX kernel vs Embree, in one run, same machine.

Prints: BVH build time; JAX compile time (separately); JAX and Embree rays/s and their ratio
on 64 lander + 64 rover frames of 128 x 128; Embree's host query alone beside the whole
Embree path (the hits finished by the kernel's triangle test in a jitted program); agreement
of the two (hit masks, t); mean traversal steps per ray (every 8th ray); peak RSS; the time
per ray when the triangle count is doubled (it should grow like a logarithm); and the time per
member of a sensitivity batch whose members move the sensors (quick preset), with the members'
rays cast by the Embree host callback and by the JAX kernel, in the same process.

    .venv/bin/python experiments/bench_raycast.py            # the issue's figures
    .venv/bin/python experiments/bench_raycast.py --sweep    # + the design-variant table
    .venv/bin/python experiments/bench_raycast.py --frames 8 --no-double   # quick look
    .venv/bin/python experiments/bench_raycast.py --method morton          # the older tree
    .venv/bin/python experiments/bench_raycast.py --no-paper --members 4   # members only
    .venv/bin/python experiments/bench_raycast.py --members 0   # no member batch

The design measurements and full runs behind the kernel are in docs/BENCHMARKS.md
("Ray casting").

(`--sweep` reruns the width, lanes and pool-vs-chunk rows on the current machine.)
"""

from __future__ import annotations

import argparse
import math
import resource
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from skylight_jax.core import runtime
from skylight_jax.experiment import presets
from skylight_jax.raycast import caster
from skylight_jax.raycast.bvh import build_bvh
from skylight_jax.scene.generate import SceneConfig, make_scene
from skylight_jax.sensing import sensors

runtime.use_host_cores()  # before JAX starts: every core a host device, as the CLI does


def lander_poses(n: int, scene) -> sensors.Pose:
    """A straight glide over the pit (paper 4.3: ~7.5 m/s along, 3.5 m/s down), the sensor
    aimed at the pit centre, from 350 m before it to 50 m before it."""
    s = np.linspace(0.0, 1.0, n)
    x = -350.0 + 300.0 * s
    z = 250.0 - 300.0 * s * 3.5 / 7.5
    pos = np.stack([x, np.zeros(n) + 5.0, z], axis=1)
    to_pit = np.array([0.0, 0.0, -scene.pit_depth / 2]) - pos
    pan = np.degrees(np.arctan2(to_pit[:, 1], to_pit[:, 0]))
    tilt = np.degrees(np.arctan2(to_pit[:, 2], np.hypot(to_pit[:, 0], to_pit[:, 1])))
    return sensors.make_pose(pos, pan, tilt)


def rover_poses(n: int, scene) -> sensors.Pose:
    """A rover circling the pit at 45-60 m with its mast head 1.5 m up, looking inward and
    outward in turn (paper 4.4), tilted 15 degrees down."""
    a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    r = scene.pit_radius + 15.0 + 15.0 * (np.arange(n) % 2)
    xy = np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
    z = scene.terrain_height(xy) + 1.5
    pos = np.column_stack([xy, z])
    pan = np.degrees(a) + 180.0 + 90.0 * (np.arange(n) % 4 == 3)
    return sensors.make_pose(pos, pan, np.full(n, -15.0))


def frame_rays(poses, spec):
    d = sensors.ray_directions(poses, spec)  # (m, n, 3)
    o = jnp.broadcast_to(poses.position[:, None, :], d.shape)
    return np.asarray(o.reshape(-1, 3)), np.asarray(d.reshape(-1, 3))


def timed(fn, repeats=1):
    best = math.inf
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best, out


_COMPILED: dict = {}


def run_jax(bvh, o, d, max_range, chunk, steps=8):
    """(compile s or None when reused, run s, hits) of the production JAX path."""
    oj, dj = jnp.asarray(o), jnp.asarray(d)
    key = (bvh.nodes.shape, bvh.depth, oj.shape, chunk, steps)
    t_compile = None
    if key not in _COMPILED:
        t0 = time.perf_counter()
        _COMPILED[key] = caster._cast_jit.lower(
            bvh, oj, dj, jnp.float32(max_range), chunk_size=chunk, steps_per_iter=steps
        ).compile()
        t_compile = time.perf_counter() - t0
    compiled = _COMPILED[key]
    t_run, hits = timed(lambda: compiled(bvh, oj, dj, jnp.float32(max_range)))
    return t_compile, t_run, hits


def steps_per_ray(bvh, o, d, max_range, sample=8):
    """Mean traversal steps (node visits) per ray over every `sample`-th ray."""
    oj = jnp.asarray(o[::sample])
    dj = jnp.asarray(d[::sample])
    tl = caster._t_limit(dj, jnp.float32(max_range))

    @jax.jit
    def count(oj, dj, tl):
        def one(o1, d1, t1):
            ok = caster._ray_ok(o1, d1, t1)
            o_s, d_s = caster._sanitize(o1, d1, ok)
            ray = caster._prepare_ray(o_s, d_s)
            st = caster._init_state(bvh, ok, t1)
            _, k = jax.lax.while_loop(
                lambda c: c[0].node >= 0,
                lambda c: (caster._step(bvh, ray, c[0]), c[1] + 1),
                (st, jnp.int32(0)),
            )
            return k

        return jax.lax.map(lambda x: jax.vmap(one)(*x), (oj.reshape(-1, 256, 3),
                           dj.reshape(-1, 256, 3), tl.reshape(-1, 256)))

    return float(np.mean(np.asarray(count(oj, dj, tl))))


def run_embree(bvh, o, d, max_range):
    caster.cast_rays(bvh, o[:64], d[:64], max_range, backend="embree")  # build its scene
    return timed(lambda: caster.cast_rays(bvh, o, d, max_range, backend="embree").t, repeats=2)


def run_embree_host(bvh, o, d, max_range):
    """Seconds of Embree's host query alone (no triangle-test refinement, no JAX)."""
    from skylight_jax.raycast import embree

    scene = caster.embree_scene(bvh)
    tl = (max_range / np.linalg.norm(d, axis=1)).astype(np.float32)
    return timed(lambda: embree.host_first_hits(scene.token, o, d, tl)[0], repeats=2)[0]


def agreement(a, b):
    ha, hb = np.asarray(a.triangle) >= 0, np.asarray(b.triangle) >= 0
    both = ha & hb
    ta, tb = np.asarray(a.t)[both], np.asarray(b.t)[both]
    ok_t = np.abs(ta - tb) <= 1e-4 * tb + 1e-4
    return float(np.mean(ha == hb)), float(np.mean(ok_t)) if both.any() else 1.0


def peak_rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench_scene(cfg, n_frames, chunk, label, width=4, method="sah"):
    t0 = time.perf_counter()
    scene = make_scene(cfg)
    t_scene = time.perf_counter() - t0
    mesh = scene.mesh
    t0 = time.perf_counter()
    bvh = build_bvh(mesh.vertices, mesh.faces, width=width, method=method)
    jax.block_until_ready(bvh.nodes)
    t_build = time.perf_counter() - t0
    print(
        f"[{label}] scene {len(mesh.faces):,} triangles (made in {t_scene:.1f} s); "
        f"BVH build {t_build:.2f} s ({method}, width {bvh.width}, depth {bvh.depth}, "
        f"{bvh.n_nodes:,} nodes)",
        flush=True,
    )
    rows = {}
    for name, spec, poses in (
        ("lander", sensors.LANDER_LIDAR, lander_poses(n_frames, scene)),
        ("rover", sensors.ROVER_LIDAR, rover_poses(n_frames, scene)),
    ):
        o, d = frame_rays(poses, spec)
        t_compile, t_jax, hits_jax = run_jax(bvh, o, d, spec.max_range, chunk)
        t_emb, _ = run_embree(bvh, o, d, spec.max_range)
        hits_emb = caster.cast_rays(bvh, o, d, spec.max_range, backend="embree")
        if hasattr(caster, "embree_scene"):  # absent before the Embree scene handle
            t_host = run_embree_host(bvh, o, d, spec.max_range)
            print(f"[{label}] {name:6s} Embree host query {len(o) / t_host:,.0f} rays/s, whole "
                  f"Embree path {len(o) / t_emb:,.0f} rays/s (finishing the hits: "
                  f"{1e3 * (t_emb - t_host):.0f} ms)", flush=True)
        mask_agree, t_agree = agreement(hits_jax, hits_emb)
        steps = steps_per_ray(bvh, o, d, spec.max_range)
        n = len(o)
        n_dev = len(jax.local_devices())
        t_dev = t_jax
        if n_dev > 1:  # the same kernel with the rays split over every local device
            def cast_all(o=o, d=d, r=spec.max_range):
                return caster.cast_rays(bvh, o, d, r, backend="jax", chunk_size=chunk).t

            jax.block_until_ready(cast_all())  # compile
            t_dev, t_all = timed(cast_all)
            same = np.array_equal(np.asarray(t_all), np.asarray(hits_jax.t))
            print(f"[{label}] {name:6s} {n_dev} devices: JAX {n / t_dev:,.0f} rays/s, "
                  f"JAX/Embree {t_emb / t_dev:.3f}; t identical to one device: {same}",
                  flush=True)
        rows[name] = (n, t_compile, t_jax, t_emb, t_dev)
        print(
            f"[{label}] {name:6s} {n_frames} frames x {spec.n_rays} rays = {n:,}: "
            + (
                "JAX compile (same shapes: reused), "
                if t_compile is None
                else f"JAX compile {t_compile:.1f} s, "
            )
            + f"JAX {n / t_jax:,.0f} rays/s, "
            f"Embree {n / t_emb:,.0f} rays/s, JAX/Embree {t_emb / t_jax:.3f}; "
            f"hit-mask agreement {100 * mask_agree:.3f}%, t within tol {100 * t_agree:.3f}%, "
            f"hit fraction {np.mean(np.asarray(hits_emb.triangle) >= 0):.2f}, "
            f"{steps:.1f} steps/ray",
            flush=True,
        )
    n_all = sum(r[0] for r in rows.values())
    t_jax_all = sum(r[2] for r in rows.values())
    t_emb_all = sum(r[3] for r in rows.values())
    t_dev_all = sum(r[4] for r in rows.values())
    print(
        f"[{label}] all    {n_all:,} rays: JAX 1 device {n_all / t_jax_all:,.0f} rays/s, "
        f"Embree {n_all / t_emb_all:,.0f} rays/s, ratio {t_emb_all / t_jax_all:.3f}; JAX "
        f"{len(jax.local_devices())} device(s) {n_all / t_dev_all:,.0f} rays/s, ratio "
        f"{t_emb_all / t_dev_all:.3f}; peak RSS {peak_rss_mb():,.0f} MB",
        flush=True,
    )
    return len(mesh.faces), t_jax_all / n_all, t_emb_all / n_all, bvh, scene


def sweep(bvh, scene, n_frames):
    """The design-variant table on the current machine (a subset of frames)."""
    poses = jax.tree_util.tree_map(
        lambda a, b: jnp.concatenate([a, b]),
        lander_poses(n_frames, scene),
        rover_poses(n_frames, scene),
    )
    o, d = frame_rays(poses, sensors.ROVER_LIDAR)
    oj, dj = jnp.asarray(o), jnp.asarray(d)
    tl = jnp.full((len(o),), 200.0, jnp.float32)
    t_emb, _ = run_embree(bvh, o, d, 200.0)
    print(f"\nvariant table ({len(o):,} rays; Embree {len(o) / t_emb:,.0f} rays/s)")

    def plain(chunk):
        """lax.map over chunks of vmap(single-ray while loop): lanes wait for the slowest."""

        @jax.jit
        def f(oj, dj, tl):
            k = len(o) // chunk
            shaped = (oj.reshape(k, chunk, 3), dj.reshape(k, chunk, 3), tl.reshape(k, chunk))
            return jax.lax.map(
                lambda x: jax.vmap(caster._cast_one, (None, 0, 0, 0))(bvh, *x), shaped
            )[0]

        return f

    variants = {f"vmap(while) chunks of {c}": plain(c) for c in (1024, 4096)}
    for lanes in (1024, 4096, 16384):
        for steps in (1, 8):
            variants[f"refilled pool, {lanes} lanes, {steps} step(s)/refill"] = jax.jit(
                lambda oj, dj, tl, lanes=lanes, steps=steps: (
                    caster._cast_chunked(bvh, oj, dj, tl, lanes, steps).t
                )
            )
    for name, f in variants.items():
        t0 = time.perf_counter()
        jax.block_until_ready(f(oj, dj, tl))
        first = time.perf_counter() - t0
        t, _ = timed(lambda f=f: f(oj, dj, tl))
        print(
            f"  {name:42s} compile+run {first:5.1f} s  {len(o) / t:9,.0f} rays/s  "
            f"{t_emb / t:.3f} x Embree",
            flush=True,
        )


def bench_members(n_members: int, backends, max_frames=None, vmap_methods=()):
    """Seconds per member of a sensitivity batch whose members move the sensors (quick
    preset, every frame of every source), each backend timed twice in this process (the
    first call compiles); `vmap_methods` adds Embree rows batched other ways."""
    from skylight_jax.core import runtime
    from skylight_jax.experiment import runner
    from skylight_jax.raycast import embree
    from skylight_jax.studies import sensitivity

    t0 = time.perf_counter()
    base = runner.run(presets.preset("quick"), progress=False)
    frames = {k: int(np.shape(p.pan)[0]) for k, p in (
        ("lander", base.artifacts["lander"].mission["lander"].poses),
        ("rover", base.artifacts["rover"].mission["rover"].poses),
        ("informed", base.artifacts["plan"].views))}
    print(f"\n[members] quick preset run {time.perf_counter() - t0:.1f} s; frames per member "
          f"{frames}, {len(jax.devices())} device(s)", flush=True)
    params = sensitivity.batch_params(n_members, pointing_std_deg=0.5,
                                 lander_pos_std=0.5, seed=np.arange(n_members))
    for backend in backends:
        times = []
        for _ in range(2):
            t0 = time.perf_counter()
            out = sensitivity.sensitivity(base, params, backend=backend, max_frames=max_frames)
            times.append(time.perf_counter() - t0)
        print(f"[members] {backend:6s} {n_members} moving-sensor members: first call (compile + "
              f"run) {times[0]:.1f} s, second {times[1]:.2f} s = {times[1] / n_members:.2f} s "
              f"per member; combined coverage {np.round(out['combined_coverage'], 4).tolist()}; "
              f"peak RSS {peak_rss_mb():,.0f} MB", flush=True)
    for method in vmap_methods:
        f, static = sensitivity.member_and_inputs(base, params, max_frames=max_frames,
                                             backend="embree")
        static = (embree.scene(base.artifacts["bvh"], vmap_method=method),) + static[1:]
        mesh = runtime.batch_mesh()
        batch = sensitivity._batch_fn(f, len(static), mesh=mesh)
        times = []
        for _ in range(2):
            t0 = time.perf_counter()
            runtime.sharded_map(batch, params, mesh=mesh, static=static)
            times.append(time.perf_counter() - t0)
        print(f"[members] embree vmap_method={method}: first call {times[0]:.1f} s, second "
              f"{times[1]:.2f} s = {times[1] / n_members:.2f} s per member", flush=True)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=64, help="lander and rover frames (each)")
    p.add_argument("--chunk", type=int, default=None, help="JAX lanes (default per backend)")
    p.add_argument("--no-double", action="store_true", help="skip the doubled-triangle run")
    p.add_argument("--sweep", action="store_true", help="also print the design-variant table")
    p.add_argument("--width", type=int, default=4, help="BVH width")
    p.add_argument("--method", default="sah", choices=("sah", "morton"), help="BVH build")
    p.add_argument("--members", type=int, default=2,
                   help="moving-sensor members of the timed sensitivity batch (quick preset; "
                        "0 skips it)")
    p.add_argument("--member-backends", default="embree,jax",
                   help="backends of the member casts, comma-separated")
    p.add_argument("--vmap-methods", default="",
                   help="extra Embree batchings to time, e.g. sequential,broadcast_all")
    p.add_argument("--no-paper", action="store_true", help="skip the paper-scene ray casts")
    args = p.parse_args(argv)
    if args.frames < 1 or args.members < 0:
        print("--frames must be >= 1 and --members >= 0", file=sys.stderr)
        return 2
    chunk = args.chunk or caster.default_chunk_size()
    print(
        f"jax {jax.__version__} on {jax.default_backend()} ({jax.devices()[0].device_kind}); "
        f"lanes {chunk}",
        flush=True,
    )
    if args.members:
        bench_members(args.members, [b for b in args.member_backends.split(",") if b],
                      vmap_methods=[m for m in args.vmap_methods.split(",") if m])
    if args.no_paper:
        print(f"peak RSS {peak_rss_mb():,.0f} MB")
        return 0
    base = SceneConfig()
    n1, tj1, te1, bvh, scene = bench_scene(
        base, args.frames, chunk, "paper", args.width, args.method
    )
    if args.sweep:
        sweep(bvh, scene, max(2, args.frames // 8))
    del bvh
    if not args.no_double:
        doubled = SceneConfig(spacing=base.spacing / math.sqrt(2.0))
        n2, tj2, te2, _, _ = bench_scene(
            doubled, args.frames, chunk, "doubled", args.width, args.method
        )
        print(
            f"\ntriangles x{n2 / n1:.2f}: JAX time/ray x{tj2 / tj1:.2f}, "
            f"Embree time/ray x{te2 / te1:.2f} (log2 growth would be "
            f"x{math.log2(n2) / math.log2(n1):.2f}, linear x{n2 / n1:.2f})"
        )
    print(f"peak RSS {peak_rss_mb():,.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
