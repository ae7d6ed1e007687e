"""Export round trips: .npz (model + grid + meta), PLY via trimesh and our reader, OctoMap .bt;
file modes; the models/ directory of a run."""

import importlib.util
import os

import numpy as np
import pytest

from skylight_jax.voxels import export
from skylight_jax.voxels import traversal as V
from skylight_jax.voxels.grid import VoxelGrid

GRID = VoxelGrid((-1.0, -2.0, 0.5), 0.5, (4, 5, 3))


@pytest.fixture(scope="module")
def model():
    rng = np.random.default_rng(0)
    return rng.choice([V.UNSEEN, V.EMPTY, V.OCCUPIED], GRID.shape).astype(np.uint8)


def _brute_centres(model):
    out = []
    for i in range(GRID.shape[0]):
        for j in range(GRID.shape[1]):
            for k in range(GRID.shape[2]):
                if model[i, j, k] == V.OCCUPIED:
                    out.append([GRID.origin[a] + (idx + 0.5) * 0.5
                                for a, idx in enumerate((i, j, k))])
    return np.array(out)


def test_npz_round_trip(tmp_path, model):
    path = tmp_path / "m.npz"
    export.save_model_npz(path, model, GRID, source="lander", coverage=0.46)
    got, grid, meta = export.load_model_npz(path)
    np.testing.assert_array_equal(got, model)
    assert got.dtype == np.uint8 and grid == GRID
    assert meta == {"source": "lander", "coverage": 0.46}
    assert [p.name for p in tmp_path.iterdir()] == ["m.npz"]  # no temporary left behind


def test_npz_bad_input(tmp_path, model):
    with pytest.raises(ValueError, match="grid shape"):
        export.save_model_npz(tmp_path / "a.npz", model[:2], GRID)
    with pytest.raises(ValueError, match="voxel states"):
        export.save_model_npz(tmp_path / "a.npz", model.astype(np.int32) + 3, GRID)
    with pytest.raises(ValueError, match="JSON"):
        export.save_model_npz(tmp_path / "a.npz", model, GRID, bad=object())
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="not a skylight_jax voxel model"):
        export.load_model_npz(tmp_path / "other.npz")
    assert not (tmp_path / "a.npz").exists()


def test_atomic_write_keeps_old_file_on_failure(tmp_path, model, monkeypatch):
    path = tmp_path / "m.npz"
    export.save_model_npz(path, model, GRID)
    before = path.read_bytes()

    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        export.save_model_npz(path, np.zeros_like(model), GRID)
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["m.npz"]


@pytest.mark.parametrize("binary", [True, False])
def test_ply_matches_occupied_centres(tmp_path, model, binary):
    import trimesh

    path = tmp_path / "occ.ply"
    n = export.save_ply(path, model, GRID, binary=binary)
    want = _brute_centres(model)
    assert n == len(want) == int(np.sum(model == V.OCCUPIED))
    np.testing.assert_allclose(export.load_ply_points(path), want, atol=1e-6)
    cloud = trimesh.load(path)
    np.testing.assert_allclose(np.asarray(cloud.vertices), want, atol=1e-6)


def test_ply_empty_model(tmp_path):
    path = tmp_path / "none.ply"
    assert export.save_ply(path, np.zeros(GRID.shape, np.uint8), GRID) == 0
    assert export.load_ply_points(path).shape == (0, 3)


def test_octomap_bt_round_trip(tmp_path, model):
    octomap = pytest.importorskip("octomap")
    # An origin on OctoMap's lattice (multiples of the resolution), so voxels map one to one.
    path = tmp_path / "m.bt"
    n = export.save_octomap_bt(path, model, GRID)
    assert n == int(np.sum(model != V.UNSEEN))
    tree = octomap.OcTree(0.5)
    assert tree.readBinary(str(path).encode())
    centres = GRID.voxel_centers(np.argwhere(np.ones(GRID.shape, bool)).astype(float))
    for c, state in zip(centres, model.ravel(), strict=True):
        if state == V.UNSEEN:
            with pytest.raises(octomap.NullPointerException):
                tree.isNodeOccupied(tree.search(c))
        else:
            assert tree.isNodeOccupied(tree.search(c)) == (state == V.OCCUPIED)


def test_octomap_missing_gives_clear_import_error(tmp_path, model, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_octomap(name, *args, **kwargs):
        if name == "octomap":
            raise ImportError("No module named 'octomap'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_octomap)
    with pytest.raises(ImportError, match="pip install octomap-python"):
        export.save_octomap_bt(tmp_path / "m.bt", model, GRID)


@pytest.mark.parametrize("umask", [0o022, 0o077])
def test_model_files_have_the_shared_mode(tmp_path, model, umask):
    """Model files get 0644 less the umask, like every other output (mkstemp alone is 0600)."""
    import stat

    old = os.umask(umask)
    try:
        export.save_model_npz(tmp_path / "m.npz", model, GRID)
        export.save_ply(tmp_path / "m.ply", model, GRID)
        export.save_ply(tmp_path / "a.ply", model, GRID, binary=False)
        names = ["a.ply", "m.npz", "m.ply"]
        if importlib.util.find_spec("octomap") is not None:
            export.save_octomap_bt(tmp_path / "m.bt", model, GRID)
            names.append("m.bt")
    finally:
        os.umask(old)
    assert sorted(os.listdir(tmp_path)) == sorted(names)
    for name in names:
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o644 & ~umask, name


def test_run_models_directory(tmp_path, model):
    """models/ of a run directory: every model as .npz and .ply, the ground truth included."""
    import stat
    import types

    from skylight_jax.experiment import outputs

    truth = model == V.OCCUPIED
    art = {"grid": GRID, "truth": truth}
    for name, m in (("lander", model), ("rover", np.where(truth, V.EMPTY, model)),
                    ("combined", model)):
        art[name] = types.SimpleNamespace(model=m.astype(np.uint8))
    outputs._write_models(tmp_path / "models", art)
    files = sorted(p.name for p in (tmp_path / "models").iterdir())
    assert files == sorted(f"{n}.{e}" for n in ("lander", "rover", "combined", "truth")
                           for e in ("npz", "ply"))
    np.testing.assert_allclose(export.load_ply_points(tmp_path / "models" / "truth.ply"),
                               _brute_centres(model), atol=1e-6)
    got, grid, meta = export.load_model_npz(tmp_path / "models" / "truth.npz")
    np.testing.assert_array_equal(got == V.OCCUPIED, truth)
    assert grid == GRID and meta == {"scenario": "truth"}
    umask = os.umask(0)
    os.umask(umask)
    for p in (tmp_path / "models").iterdir():
        assert stat.S_IMODE(p.stat().st_mode) == 0o644 & ~umask, p.name
