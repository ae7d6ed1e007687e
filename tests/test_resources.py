"""Resource estimates: refusals before any work, suggested values that fit, calibration."""

import json
import subprocess
import sys
import tracemalloc

import numpy as np
import pytest

from skylight_jax.core.errors import ConfigError
from skylight_jax.experiment import presets, resources
from skylight_jax.missions import trajectories
from skylight_jax.scene.generate import make_scene
from skylight_jax.voxels import truth

GIB = 2**30
MACHINE = 24 * GIB  # the 2-core 24 GiB machine the estimate was calibrated on


def _cfg(name, *sets):
    cfg = presets.preset(name)
    for s in sets:
        cfg = presets.apply_set(cfg, s)
    return cfg


def test_paper_voxel_005_is_refused_in_seconds_with_a_value_that_fits():
    cfg = _cfg("paper", "voxel_size=0.05")
    tracemalloc.start()  # no timed assertion: the check must build nothing large
    try:
        with pytest.raises(ConfigError) as info:
            resources.check(cfg, memory_bytes=MACHINE)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 200e6, peak  # the grid it refuses would be 3.6 G voxels
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith("voxel_size=0.05 does not fit:") and "int32 voxel ids" in msg
    assert "peak ~" in msg and "grid 2000 x 2000 x " in msg
    fit = float(msg.rsplit("voxel_size=", 1)[1])
    assert 0.05 < fit < 0.1
    est = resources.check(_cfg("paper", f"voxel_size={fit}"), memory_bytes=MACHINE)
    assert est.voxels < resources.INT32_MAX and est.peak_bytes <= MACHINE
    # "nearest": a step finer no longer fits
    finer = round(fit - 0.001, 3)
    with pytest.raises(ConfigError):
        resources.check(_cfg("paper", f"voxel_size={finer}"), memory_bytes=MACHINE)


def test_the_int32_limit_alone_is_refused_whatever_the_memory():
    cfg = _cfg("paper", "voxel_size=0.05")
    with pytest.raises(ConfigError, match="int32 voxel ids") as info:
        resources.check(cfg, memory_bytes=2**50)
    fit = float(str(info.value).rsplit("voxel_size=", 1)[1])
    est = resources.check(_cfg("paper", f"voxel_size={fit}"), memory_bytes=2**50)
    assert est.voxels + 1 <= resources.INT32_MAX


@pytest.mark.parametrize("name", ["paper", "quick", "small"])
def test_presets_fit(name):
    est = resources.check(_cfg(name), memory_bytes=MACHINE)
    assert 0 < est.peak_bytes < 4e9


def test_memory_refusal_names_the_dominant_field():
    cfg = _cfg("small", "voxel_size=0.1")
    est = resources.estimate(cfg)
    memory = int(est.peak_bytes * 0.8)
    with pytest.raises(ConfigError, match=r"^voxel_size=0.1 does not fit: ~.* of memory") as e:
        resources.check(cfg, memory_bytes=memory)
    fit = float(str(e.value).rsplit("voxel_size=", 1)[1])
    assert fit > 0.1
    resources.check(_cfg("small", f"voxel_size={fit}"), memory_bytes=memory)


def test_too_many_rays_per_carve_call_suggests_a_lidar_resolution():
    cfg = _cfg("small", "rover_lidar.resolution=2048")
    with pytest.raises(ConfigError, match="rays per carve call exceed int32") as e:
        resources.check(cfg, memory_bytes=MACHINE)
    res = int(str(e.value).rsplit("rover_lidar.resolution=", 1)[1])
    assert 1 <= res < 2048
    resources.check(_cfg("small", f"rover_lidar.resolution={res}"), memory_bytes=MACHINE)
    with pytest.raises(ConfigError):
        resources.check(_cfg("small", f"rover_lidar.resolution={res + 1}"), memory_bytes=MACHINE)


def test_nothing_fits_says_so():
    with pytest.raises(ConfigError, match="no value of .* alone fits"):
        resources.check(_cfg("small"), memory_bytes=10**6)


@pytest.mark.parametrize("name,sets", [("small", ()), ("small", ("voxel_size=0.3",)),
                                       ("quick", ()), ("paper", ("voxel_size=1.5",))])
def test_grid_triangles_and_frames_match_what_a_run_builds(name, sets):
    cfg = _cfg(name, *sets)
    est = resources.estimate(cfg)
    scene = make_scene(cfg.scene)
    grid = truth.default_grid(scene, cfg.voxel_size)
    assert est.grid_shape[:2] == grid.shape[:2]
    # z: the relief above the rim is estimated, at most a few voxels or 10 % more
    assert grid.shape[2] <= est.grid_shape[2] <= max(grid.shape[2] * 1.1, grid.shape[2] + 3)
    assert est.triangles == pytest.approx(len(scene.mesh.faces), rel=0.01)
    lander = trajectories.lander_flyover(scene, cfg.lander)
    rover = trajectories.naive_rover_path(scene, cfg.rover_lidar, lander.landing_site[:2],
                                      cfg.rover)
    assert est.frames[:2] == (len(lander.times_s), len(rover.kind))


def test_run_refuses_before_any_work(monkeypatch):
    from skylight_jax.experiment import runner

    def boom(*a, **k):
        raise AssertionError("work started")

    monkeypatch.setattr(runner, "make_scene", boom)
    monkeypatch.setattr(resources, "available_memory", lambda: MACHINE)
    with pytest.raises(ConfigError, match="voxel_size=0.05 does not fit"):
        runner.run(_cfg("paper", "voxel_size=0.05"), progress=False)


@pytest.mark.slow
def test_cli_refuses_voxel_005_before_building_anything(tmp_path):
    out = tmp_path / "r"
    p = subprocess.run([sys.executable, "-c", _REFUSE, "run", "--preset", "paper",
                        "--set", "voxel_size=0.05", "--out", str(out), "--quiet"],
                       capture_output=True, text=True, timeout=600,
                       env={"JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin"})
    # no timed assertion: the refusal must come before any scene or model is built, so the
    # process stays far below the 61.7 GB the run would need
    rec = json.loads(p.stdout.strip().splitlines()[-1])
    assert rec["code"] == 2 and rec["hwm"] < 1e9, (rec, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert "voxel_size=0.05 does not fit" in lines[0] and "nearest value that fits" in lines[0]
    assert not out.exists() and list(tmp_path.iterdir()) == []


_CHILD = r"""
import json, sys
sys.path.insert(0, sys.argv[1])
from conftest import tiny_config
from skylight_jax.experiment import outputs, resources, runner
cfg = tiny_config()
est = resources.estimate(cfg)
outputs.write_run(runner.run(cfg, progress=False), sys.argv[2])
# VmHWM, not getrusage: ru_maxrss keeps the high-water mark of the process that forked
# this one (pytest's, gigabytes late in the suite) across exec; VmHWM is this image's own.
hwm = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:"))
print(json.dumps({"rss": hwm * 1024, "est": est.peak_bytes}))
"""


@pytest.mark.slow
def test_estimate_is_within_a_factor_of_the_measured_peak(request, tmp_path):
    """A small-preset (tiny) run and its run directory, as the CLI does them: the peak
    resident set against the estimate, within 1.5x either way (the calibration of
    docs/BENCHMARKS.md is within 0.9-1.2x)."""
    tests_dir = str(request.path.parent)
    p = subprocess.run([sys.executable, "-c", _CHILD, tests_dir, str(tmp_path / "run")],
                       capture_output=True, text=True, timeout=600, check=True)
    m = json.loads(p.stdout.strip().splitlines()[-1])
    assert 1 / 1.5 < m["rss"] / m["est"] < 1.5, m


def test_estimate_dict_is_json_ready():
    d = resources.estimate(_cfg("small")).to_dict()
    json.dumps(d)
    assert d["voxels"] == int(np.prod(d["grid_shape"]))


_REFUSE = r"""
import json, sys
from skylight_jax import cli
code = cli.main(sys.argv[1:])
hwm = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:"))
print(json.dumps({"code": code, "hwm": hwm * 1024}))
"""


def _refuse(tmp_path, *sets, preset="paper"):
    """`skylight-jax run --preset <preset> --set ...` in a fresh process: (exit status, its
    one-line stderr, the process's peak resident memory)."""
    args = ["run", "--preset", preset, "--out", str(tmp_path / "r"), "--quiet"]
    for s in sets:
        args += ["--set", s]
    p = subprocess.run([sys.executable, "-c", _REFUSE, *args], capture_output=True, text=True,
                       timeout=300, env={"JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin"})
    out = json.loads(p.stdout.strip().splitlines()[-1])
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert not (tmp_path / "r").exists() and list(tmp_path.iterdir()) == []
    return out["code"], lines[0], out["hwm"]


@pytest.mark.slow
def test_a_fine_candidate_grid_is_refused_naming_it_without_building_it(tmp_path):
    """``--set planner.grid_spacing_m=0.01`` on the paper preset: 10**8 candidate positions,
    refused by the pre-flight naming the key the user set (it named
    planner.score_resolution) and the nearest value that fits; the estimate counts the grid
    instead of building it (it held 6.5 GB), so the process stays under 1 GB."""
    code, line, hwm = _refuse(tmp_path, "planner.grid_spacing_m=0.01")
    assert code == 2
    assert line.startswith("skylight-jax: error: planner.grid_spacing_m=0.01 does not fit:")
    assert "view-scoring ids exceed int32" in line
    assert hwm < 1e9, f"{hwm / 1e9:.2f} GB before the refusal"
    fit = float(line.rsplit("the nearest value that fits is planner.grid_spacing_m=", 1)[1])
    assert 0.01 < fit < 5
    resources.check(_cfg("paper", f"planner.grid_spacing_m={fit}"), memory_bytes=MACHINE)


def test_the_candidate_count_is_the_built_grid(monkeypatch):
    """`planning.candidate_count` in closed form (forced) equals the built candidate set."""
    import types

    from skylight_jax.planning import candidates as planning
    from skylight_jax.planning.config import PlannerConfig

    for target, pit, spacing, keepout, ring in [(100, 30, 5, 7.5, 0), (100, 30, 0.37, 7.5, 2),
                                                 (60, 10, 1.3, 3, 0), (100, 30, 0.05, 20, 0.3),
                                                 (100, 30, 40, 7.5, 0)]:
        h = target / 2
        site = types.SimpleNamespace(pit_center=np.zeros(2), pit_radius=pit,
                                     target_bounds=((-h, -h), (h, h)),
                                     terrain_height=lambda xy: np.zeros(np.shape(xy)[:-1]))
        cfg = PlannerConfig(grid_spacing_m=spacing, ring_spacing_m=ring)
        rover = trajectories.NaiveRoverConfig(keepout_width_m=keepout)
        built = len(planning.candidate_positions(site, cfg, rover=rover))
        monkeypatch.setattr(planning, "_COUNT_EXACT", 0)
        assert planning.candidate_count(site, cfg, rover=rover) == built
        monkeypatch.undo()


@pytest.mark.slow
@pytest.mark.parametrize("sets,needle", [
    # one cell, centred on the pit: no candidate (a ZeroDivisionError after the lander stage)
    (["planner.grid_spacing_m=100"], "planner.grid_spacing_m=100.0 leaves no candidate rover "
     "position: the planner's 1 x 1 grid"),
    (["planner.grid_spacing_m=1e6"], "planner.grid_spacing_m must be <= 33.33 metres here"),
    # the keep-out disc covers the target area (a math domain error in the naive path)
    (["rover.keepout_width_m=1e4"], "NaiveRoverConfig.keepout_width_m must be in [0, 40.7107) "
     "metres"),
    # in range, but beyond the outermost cell centres
    (["rover.keepout_width_m=40"], "rover.keepout_width_m=40.0 leaves no candidate rover "
     "position"),
    # the greedy budget's rays per carve call (it named rover_lidar.resolution)
    (["planner.max_steps=100000000"], "planner.max_steps=100000000 does not fit: up to "),
])
def test_values_that_leave_no_plan_are_refused_up_front(sets, needle, tmp_path):
    code, line, hwm = _refuse(tmp_path, *sets)
    assert code == 2 and needle in line, line
    assert hwm < 1e9


def test_a_wide_keepout_ring_plans_the_naive_path():
    """A keep-out ring far enough out that the naive rover's far-wall frames look past the
    pit (a math domain error in `_far_wall_half_angle`): the estimate (which plans the naive
    path) works and the path circles the pit with far-wall frames."""
    cfg = _cfg("small", "rover.keepout_width_m=20")
    resources.check(cfg, memory_bytes=MACHINE)
    flat = resources._flat_site(cfg.scene.target_size, cfg.scene.pit_radius)
    path = trajectories.naive_rover_path(flat, cfg.rover_lidar, np.array([25.0, 25.0]), cfg.rover)
    assert np.sum(path.kind == trajectories.FRAME_FAR_WALL) >= 2


def test_planning_with_no_candidate_is_one_line():
    from skylight_jax.planning import views
    from skylight_jax.planning.config import PlannerConfig

    scene = make_scene(presets.preset("small").scene)
    grid = truth.default_grid(scene, 2.0)
    model = np.zeros(grid.shape, np.uint8)
    with pytest.raises(ConfigError, match=r"planner.grid_spacing_m=1000 leaves no candidate"):
        views.plan_rover_views(model, grid, scene, np.array([25.0, 25.0]),
                               PlannerConfig(grid_spacing_m=1000.0))
