import json

import numpy as np
import pytest
import trimesh

from facegen.core.errors import BadInputError, WriteError
from facegen.data import identity_weights, import_scans, load_dataset, sample_ict
from facegen.io import kit
from facegen.io.obj import PolyMesh, write_obj


@pytest.fixture(scope="module")
def small_set(kit_dir, tmp_path_factory):
    return sample_ict(kit_dir, 6, 7, tmp_path_factory.mktemp("d") / "ict6", progress=False)


def test_item_depends_only_on_seed_and_index(kit_dir, small_set, tmp_path):
    bigger = sample_ict(kit_dir, 9, 7, tmp_path / "ict9", progress=False)
    np.testing.assert_array_equal(bigger.vertices[:6], small_set.vertices)
    other_seed = sample_ict(kit_dir, 2, 8, tmp_path / "seed8", progress=False)
    assert np.abs(other_seed.vertices[0] - small_set.vertices[0]).max() > 1.0
    np.testing.assert_array_equal(identity_weights(7, [4]), identity_weights(7, range(6))[4:5])


def test_items_are_the_kits_linear_model(kit_dir, small_set):
    basis = kit.read_identity_basis(kit_dir)
    w = identity_weights(7, [3])[0]
    expected = basis.neutral + np.tensordot(w, basis.modes, axes=1)
    np.testing.assert_allclose(small_set.vertices[3], expected, atol=1e-3)
    np.testing.assert_allclose(small_set.weights()[3], w, atol=1e-6)
    # Millimetres: faces differ from the neutral by millimetres, not fractions of one.
    assert 1.0 < np.linalg.norm(small_set.vertices[3] - basis.neutral, axis=1).mean() < 30.0


def test_dataset_format(small_set, template):
    meta = json.loads((small_set.path / "dataset.json").read_text())
    assert meta["format"] == "facegen-dataset" and meta["units"] == "mm"
    assert meta["template"]["hash"] == template.hash and meta["seed"] == 7
    ds = load_dataset(small_set.path)
    assert ds.vertices.shape == (6, 11248, 3) and ds.vertices.dtype == np.float32
    assert isinstance(ds.vertices, np.memmap)
    train, val = ds.split(0.2)
    assert train.tolist() == [0, 1, 2, 3, 4] and val.tolist() == [5]
    assert ds.template().hash == template.hash


def test_existing_output_is_kept(kit_dir, small_set):
    before = (small_set.path / "vertices.npy").read_bytes()
    with pytest.raises(WriteError, match="already exists"):
        sample_ict(kit_dir, 2, 0, small_set.path, progress=False)
    assert (small_set.path / "vertices.npy").read_bytes() == before


def _scan_folder(tmp_path, template, small_set, n=3):
    folder = tmp_path / "scans"
    folder.mkdir()
    for i in range(n):
        write_obj(folder / f"scan_{i}.obj", template.polymesh(small_set.vertices[i]))
    return folder


def test_import_obj_and_ply(template, small_set, tmp_path):
    folder = _scan_folder(tmp_path, template, small_set, 2)
    trimesh.Trimesh(small_set.vertices[2] / 10.0, template.tris, process=False).export(folder / "scan_2.ply")
    ds = import_scans(folder, tmp_path / "out", progress=False)
    assert json.loads((ds.path / "names.json").read_text()) == ["scan_0.obj", "scan_1.obj", "scan_2.ply"]
    np.testing.assert_allclose(ds.vertices[:2], small_set.vertices[:2], atol=1e-5)
    # The PLY was written in cm and imported as mm: a unit mismatch shows as a 10x error.
    assert np.abs(ds.vertices[2] - small_set.vertices[2] / 10.0).max() < 1e-4
    ds_cm = import_scans(folder, tmp_path / "out_cm", units="cm", progress=False)
    np.testing.assert_allclose(ds_cm.vertices[2], small_set.vertices[2], atol=1e-3)


def _assert_refused(folder, tmp_path, message):
    out = tmp_path / "refused"
    with pytest.raises(BadInputError) as info:
        import_scans(folder, out, progress=False)
    assert message in str(info.value)
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".refused")], "staging left behind"
    return str(info.value)


def test_import_refuses_wrong_vertex_count(template, small_set, tmp_path):
    folder = _scan_folder(tmp_path, template, small_set)
    mesh = template.polymesh(small_set.vertices[0])
    extra = PolyMesh(verts=np.vstack([mesh.verts, [[0, 0, 0]]]), polys=mesh.polys, uvs=mesh.uvs, poly_uvs=mesh.poly_uvs)
    write_obj(folder / "scan_1.obj", extra)
    msg = _assert_refused(folder, tmp_path, "has 11249 vertices")
    assert "scan_1.obj" in msg


def test_import_refuses_other_connectivity(template, small_set, tmp_path):
    folder = _scan_folder(tmp_path, template, small_set)
    mesh = template.polymesh(small_set.vertices[2])
    polys = mesh.polys.copy()
    polys[100] = polys[100][[0, 2, 1, 3]]  # a twisted quad: same vertices, other edges
    polys[101] = [0, 5000, 10000, -1]
    write_obj(folder / "scan_2.obj", PolyMesh(verts=mesh.verts, polys=polys, uvs=mesh.uvs, poly_uvs=mesh.poly_uvs))
    msg = _assert_refused(folder, tmp_path, "connectivity differs from the template")
    assert "scan_2.obj" in msg


def test_import_accepts_a_triangulated_scan(template, small_set, tmp_path):
    folder = tmp_path / "tri"
    folder.mkdir()
    tris = np.c_[template.tris, -np.ones(len(template.tris), int)]
    write_obj(folder / "tri.obj", PolyMesh(verts=small_set.vertices[0].astype(float), polys=tris))
    ds = import_scans(folder, tmp_path / "out", progress=False)
    assert len(ds) == 1


def test_import_refuses_nan(template, small_set, tmp_path):
    folder = _scan_folder(tmp_path, template, small_set, 1)
    text = (folder / "scan_0.obj").read_text().splitlines()
    first_v = next(i for i, ln in enumerate(text) if ln.startswith("v "))
    text[first_v + 10] = "v nan 0 0"
    (folder / "scan_0.obj").write_text("\n".join(text) + "\n")
    _assert_refused(folder, tmp_path, "vertex 10 is not finite")


def test_import_with_a_studio_template(tmp_path):
    from synthetic import grid_mesh

    from facegen.template.parts import Parts, save_parts

    verts, polys, uvs = grid_mesh(5)
    write_obj(tmp_path / "head.obj", PolyMesh(verts=verts, polys=polys, uvs=uvs, poly_uvs=polys))
    save_parts(tmp_path / "parts.yaml", Parts(names=("all",), paired=(False,), part_ids=np.zeros(25, int)))
    scans = tmp_path / "scans"
    scans.mkdir()
    for i in range(2):
        write_obj(scans / f"s{i}.obj", PolyMesh(verts=verts + i, polys=polys))
    ds = import_scans(scans, tmp_path / "out", template_mesh=tmp_path / "head.obj",
                      parts=tmp_path / "parts.yaml", progress=False)
    np.testing.assert_allclose(ds.vertices[1], verts + 1, atol=1e-5)
    assert ds.template().hash == ds.template_hash
    assert (ds.path / "template" / "parts.yaml").exists()


def test_vertex_stack_is_cached_on_disk_and_follows_the_files(tmp_path, monkeypatch):
    """kit.vertex_stack: the same arrays as reading each OBJ, kept in $FACEGEN_CACHE/kit; an
    edited file is read again, a broken cache rebuilt, a missing or short file refused."""
    import os

    from facegen.core.errors import BadInputError, MissingInputError
    from facegen.io.obj import read_obj_vertices

    monkeypatch.setenv("FACEGEN_CACHE", str(tmp_path / "cache"))
    rng = np.random.default_rng(0)
    paths = []
    for i in range(3):
        p = tmp_path / f"s{i}.obj"
        p.write_text("".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in rng.normal(0, 5, (6, 3))) + "f 1 2 3\n")
        paths.append(p)
    want = np.stack([read_obj_vertices(p, 4) for p in paths])
    got = kit.vertex_stack(paths, 4, missing="gone")
    assert np.array_equal(got, want) and got.shape == (3, 4, 3)
    assert len(list((tmp_path / "cache" / "kit").glob("*.npz"))) == 1

    def no_parsing(*a, **k):
        raise AssertionError("parsed although cached")

    with monkeypatch.context() as m:
        m.setattr(kit, "read_obj_vertices", no_parsing)
        assert np.array_equal(kit.vertex_stack(paths, 4, missing="gone"), want)
        assert np.array_equal(kit.vertex_stack(paths, 6, missing="gone")[:, :4], want)
    paths[1].write_text("v 1 2 3\n" * 6)
    os.utime(paths[1], ns=(1, 10**18))  # another modification time even on a coarse clock
    assert np.array_equal(kit.vertex_stack(paths, 4, missing="gone")[1], np.tile([1.0, 2.0, 3.0], (4, 1)))
    for cached in (tmp_path / "cache" / "kit").glob("*.npz"):
        cached.write_bytes(b"not a zip")
    assert np.array_equal(kit.vertex_stack(paths, 4, missing="gone")[0], want[0])
    with pytest.raises(BadInputError, match="expected at least 7"):
        kit.vertex_stack(paths, 7, missing="gone")
    with pytest.raises(MissingInputError, match="gone"):
        kit.vertex_stack([*paths, tmp_path / "nope.obj"], 4, missing="gone")


def test_spread_scales_the_identity_weights(kit_dir, small_set, tmp_path):
    wide = sample_ict(kit_dir, 2, 7, tmp_path / "wide", progress=False, spread=1.5)
    basis = kit.read_identity_basis(kit_dir)
    w = identity_weights(7, [1])[0] * 1.5
    np.testing.assert_allclose(wide.vertices[1], basis.neutral + np.tensordot(w, basis.modes, axes=1), atol=1e-3)
    np.testing.assert_allclose(wide.weights()[1], w, atol=1e-5)
    assert wide.meta["source"]["spread"] == 1.5
    # the default is today's bytes: no spread key, the same vertices
    same = sample_ict(kit_dir, 2, 7, tmp_path / "same", progress=False, spread=1.0)
    np.testing.assert_array_equal(np.asarray(same.vertices), np.asarray(small_set.vertices[:2]))
    assert "spread" not in same.meta["source"]
    with pytest.raises(BadInputError, match="> 0"):
        sample_ict(kit_dir, 2, 7, tmp_path / "bad", progress=False, spread=0.0)
