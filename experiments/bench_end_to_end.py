"""End-to-end timings: wall time per stage at the quick and paper presets, and a 64-member
vmapped sensitivity batch in one call against 64 sequential calls of the same member.

    python experiments/bench_end_to_end.py [--presets quick,paper] [--members 64]
        [--batch-preset quick] [--max-frames N] [--json]

--json: only the presets' runs (no batch), one JSON line per preset: total and stage seconds
of the first run (compiles) and of the second (cached), coverage and peak RSS. It uses only
API that older trees of the package also have (``PYTHONPATH=/path/to/old/tree``).

Each preset runs twice in one process: the first run includes compilation, the second shows
the steady state (compiled executables are cached at module level). Peak RSS is reported.
The batch varies LIDAR range noise and seeds, so its members share one cast of the run's
frames (see `sensitivity.sensitivity`). Two peers: the same jitted single-member function called
once per member (isolates what vmap + sharding buy over a Python loop), and 64 sequential
full runs of the experiment at the measured cached per-run time (what a user without the
batch would do: rebuild, re-plan and re-cast per setting).
"""

import argparse
import json
import os
import resource
import time

import jax
import numpy as np

from skylight_jax.core import runtime
from skylight_jax.experiment import runner
from skylight_jax.experiment.presets import apply_set, preset
from skylight_jax.studies import sensitivity

runtime.use_host_cores()  # as the CLI does: every CPU core a JAX host device


def rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def stage_table(presets):
    rows, per_run = [], {}
    for name in presets:
        cfg = apply_set(preset(name), "figures=false")
        cfg = apply_set(cfg, "exports=false")
        for attempt in ("first (compiles)", "second (cached)"):
            res = runner.run(cfg, progress=False)
            t = res.summary["timings_s"]
            rows.append((name, attempt, t))
            per_run[name] = (t["total"], res)
            sc = res.scenarios
            cov = {k: f"{100 * sc[k]['coverage']:.1f}%" for k in sc}
            print(f"[{name} {attempt}] total {t['total']:.1f} s; coverage {cov}; "
                  f"peak RSS {rss_mb():.0f} MB", flush=True)
    stages = runner.STAGES
    print("\n| preset | run | " + " | ".join(stages) + " | total s |")
    print("|---|---|" + "---|" * (len(stages) + 1))
    for name, attempt, t in rows:
        print(f"| {name} | {attempt} | " + " | ".join(f"{t[s]:.1f}" for s in stages)
              + f" | {t['total']:.1f} |")
    return per_run


def batch_vs_sequential(res, members, max_frames, run_s):
    params = sensitivity.batch_params(members, range_std=np.linspace(0, 0.5, members),
                                 seed=np.arange(members))
    f, static = sensitivity.member_and_inputs(res, params, max_frames=max_frames)
    t0 = time.perf_counter()
    sensitivity.sensitivity(res, params, max_frames=max_frames)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    batch = sensitivity.sensitivity(res, params, max_frames=max_frames)
    batched = time.perf_counter() - t0
    one = jax.jit(f)
    member = jax.tree_util.tree_map(lambda x: x[0], params)
    jax.block_until_ready(one(member, *static))  # compile once
    t0 = time.perf_counter()
    seq = []
    for i in range(members):
        p = jax.tree_util.tree_map(lambda x, i=i: x[i], params)
        seq.append(jax.block_until_ready(one(p, *static)))
    sequential = time.perf_counter() - t0
    seq_cov = np.array([int(s["combined"]["covered"]) for s in seq])
    n_truth = int(np.asarray(res.artifacts["truth"]).sum())
    batch_cov = np.round(batch["combined_coverage"] * n_truth).astype(int)
    same = np.array_equal(seq_cov, batch_cov)
    diff = int(np.abs(seq_cov - batch_cov).max())
    print(f"\nSensitivity batch: {members} members, {len(jax.devices())} device(s) "
          f"({jax.devices()[0].platform}), frames per source <= {max_frames or 'all'}")
    print("| what | wall s | per member s | speed-up vs sequential calls |")
    print("|---|---|---|---|")
    print(f"| vmapped batch, first call (compiles) | {first:.1f} | {first / members:.2f} | |")
    print(f"| vmapped batch, one jitted call | {batched:.1f} | {batched / members:.2f} | "
          f"{sequential / batched:.1f} x |")
    print(f"| {members} sequential jitted member calls | {sequential:.1f} | "
          f"{sequential / members:.2f} | 1.0 x |")
    print(f"| {members} sequential full runs (measured run x {members}) | "
          f"{run_s * members:.0f} | {run_s:.1f} | {run_s * members / batched:.0f} x slower "
          f"than the batch |")
    print(f"batch == sequential (combined covered voxels): {same} (max difference {diff} of "
          f"{n_truth} truth voxels; XLA fuses the batched float math differently, so a return "
          f"on a voxel face can fall either side); peak RSS {rss_mb():.0f} MB")


def json_lines(presets):
    for name in presets:
        cfg = apply_set(preset(name), "figures=false")
        cfg = apply_set(cfg, "exports=false")
        runs = []
        for _ in range(2):
            res = runner.run(cfg, progress=False)
            runs.append(res.summary["timings_s"])
        sc = res.scenarios
        print(json.dumps(dict(
            bench="end_to_end", preset=name, platform=jax.default_backend(),
            devices=len(jax.devices()), first_s=round(runs[0]["total"], 2),
            second_s=round(runs[1]["total"], 2),
            stages_second={k: round(runs[1][k], 2) for k in runner.STAGES},
            coverage={k: round(sc[k]["coverage"], 4) for k in sc},
            peak_rss_mb=round(rss_mb()), load_average=round(os.getloadavg()[0], 2))),
            flush=True)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--presets", default="quick,paper")
    p.add_argument("--batch-preset", default="quick")
    p.add_argument("--members", type=int, default=64)
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--json", action="store_true", help="preset runs only, one JSON line each")
    a = p.parse_args()
    runtime.init_distributed()
    if a.json:
        json_lines([s for s in a.presets.split(",") if s])
        return
    print(f"devices: {jax.devices()}; {runner.machine()}")
    per_run = stage_table([s for s in a.presets.split(",") if s])
    if a.batch_preset not in per_run:
        per_run.update(stage_table([a.batch_preset]))
    run_s, res = per_run[a.batch_preset]
    batch_vs_sequential(res, a.members, a.max_frames, run_s)


if __name__ == "__main__":
    main()
