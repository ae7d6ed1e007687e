"""Peak memory of real runs beside `resources.estimate`: the calibration of the estimate.

Each setting runs in its own subprocess (as the CLI does: every CPU core a host device), so
``ru_maxrss`` is that run's peak resident set alone. Prints one markdown table row per setting:
the grid, the estimate's parts and total, the measured peak after `experiment.run` and after
`write_run` (figures and model exports), and measured / estimated.

    python experiments/bench_resources.py                       # the default settings
    python experiments/bench_resources.py small:voxel_size=0.5 quick
"""

from __future__ import annotations

import json
import subprocess
import sys

DEFAULT = ["small", "small:voxel_size=0.5", "small:voxel_size=0.25", "quick",
           "quick:voxel_size=0.5"]

_CHILD = r"""
import json, resource, sys, tempfile, time
from skylight_jax.core import runtime
runtime.use_host_cores()
from skylight_jax.experiment import outputs, presets, resources, runner
name, *sets = sys.argv[1].split(":")
cfg = presets.preset(name)
for s in sets:
    cfg = presets.apply_set(cfg, s)
est = resources.estimate(cfg)
t0 = time.perf_counter()
res = runner.run(cfg, progress=False)
wall = time.perf_counter() - t0
rss_run = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
with tempfile.TemporaryDirectory() as d:
    outputs.write_run(res, d + "/run")
rss_all = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
sc = res.summary["scenarios"]
print(json.dumps({
    "setting": sys.argv[1], "grid": res.summary["grid"]["shape"],
    "triangles": res.summary["scene"]["triangles"],
    "frames": {k: v["frames"] for k, v in sc.items()},
    "estimate": est.to_dict(), "rss_run": rss_run, "rss_all": rss_all, "wall_s": wall}))
"""


def measure(setting: str) -> dict:
    out = subprocess.run([sys.executable, "-c", _CHILD, setting], capture_output=True,
                         text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> None:
    settings = (sys.argv[1:] if argv is None else argv) or DEFAULT
    print("| setting | grid (est.) | grid (run) | triangles | frames l/r/c | est. GB "
          "| run peak GB | run+write peak GB | peak / est. | wall s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for s in settings:
        m = measure(s)
        e = m["estimate"]
        fr = m["frames"]
        print(f"| {s} | {'x'.join(map(str, e['grid_shape']))} | "
              f"{'x'.join(map(str, m['grid']))} | {m['triangles']} | "
              f"{fr['lander']}/{fr['rover']}/{fr['combined']} | {e['peak_bytes'] / 1e9:.2f} | "
              f"{m['rss_run'] / 1e9:.2f} | {m['rss_all'] / 1e9:.2f} | "
              f"{m['rss_all'] / e['peak_bytes']:.2f} | {m['wall_s']:.0f} |", flush=True)
        print(json.dumps(m), file=sys.stderr, flush=True)


if __name__ == "__main__":
    main()
