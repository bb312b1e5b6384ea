import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from synthetic import grid_mesh

from facegen.core.errors import BadInputError, MissingInputError
from facegen.io.obj import PolyMesh, read_obj, triangulate, write_obj


def _mixed_mesh():
    verts, polys, uvs = grid_mesh(5)
    # Make the last polygon a triangle to exercise the padded layout.
    polys = polys.copy()
    polys[-1] = [polys[-1][0], polys[-1][1], polys[-1][2], -1]
    rng = np.random.default_rng(0)
    verts = verts + rng.normal(scale=0.3, size=verts.shape)
    return PolyMesh(verts=verts, polys=polys, uvs=uvs, poly_uvs=polys.copy())


def _canonical(tris, corner_uvs):
    """Rotate each triangle to start at its smallest vertex (orientation kept), then sort rows.

    tris (T, 3) vertex ids, corner_uvs (T, 3, 2) -> the same, in a canonical order."""
    shift = np.argmin(tris, axis=1)
    order = (np.arange(3)[None] + shift[:, None]) % 3
    tris = np.take_along_axis(tris, order, 1)
    corner_uvs = np.take_along_axis(corner_uvs, order[:, :, None], 1)
    rows = np.lexsort(tris.T[::-1])
    return tris[rows], corner_uvs[rows]


def test_triangulate_keeps_polygon_order():
    polys = np.array([[0, 1, 2, 3], [3, 2, 4, -1], [4, 5, 6, 7]])
    tris = triangulate(polys)
    assert tris.tolist() == [[0, 1, 2], [0, 2, 3], [3, 2, 4], [4, 5, 6], [4, 6, 7]]


def test_obj_round_trip_keeps_positions_polygons_uvs(tmp_path):
    mesh = _mixed_mesh()
    path = tmp_path / "head.obj"
    write_obj(path, mesh, header="units: mm", texture="head_albedo.png")
    back = read_obj(path)
    np.testing.assert_allclose(back.verts, mesh.verts, atol=1e-6)
    np.testing.assert_array_equal(back.polys, mesh.polys)
    np.testing.assert_allclose(back.uvs[back.poly_uvs[back.poly_uvs >= 0]], mesh.uvs[mesh.poly_uvs[mesh.poly_uvs >= 0]], atol=1e-6)
    assert "map_Kd head_albedo.png" in (tmp_path / "head.mtl").read_text()
    assert path.read_text().startswith("# units: mm\nmtllib head.mtl\n")


def test_obj_reads_back_in_trimesh_without_reordering(tmp_path):
    mesh = _mixed_mesh()
    path = tmp_path / "head.obj"
    write_obj(path, mesh)
    tm = trimesh.load(path, process=False, maintain_order=True)
    np.testing.assert_allclose(tm.vertices, mesh.verts, atol=1e-6)
    tris = triangulate(mesh.polys)
    assert sorted(map(tuple, np.sort(tm.faces, 1))) == sorted(map(tuple, np.sort(tris, 1)))
    np.testing.assert_allclose(tm.visual.uv, mesh.uvs, atol=1e-6)


def test_template_obj_round_trip(template, tmp_path):
    path = tmp_path / "template.obj"
    write_obj(path, template.polymesh())
    back = read_obj(path)
    np.testing.assert_allclose(back.verts, template.verts, atol=1e-6)
    np.testing.assert_array_equal(back.polys, template.polys)
    np.testing.assert_array_equal(back.poly_uvs, template.poly_uvs)
    np.testing.assert_allclose(back.uvs, template.uvs, atol=1e-6)
    # maintain_order keeps the template's vertex order (trimesh then drops per-corner UVs)...
    tm = trimesh.load(path, process=False, maintain_order=True)
    np.testing.assert_allclose(tm.vertices, template.verts, atol=1e-6)
    assert sorted(map(tuple, np.sort(tm.faces, 1))) == sorted(map(tuple, np.sort(template.tris, 1)))
    # ...while plain process=False splits vertices at UV seams: every corner keeps its position and UV.
    tm = trimesh.load(path, process=False)
    dist, ids = cKDTree(template.verts).query(tm.vertices)
    assert dist.max() < 1e-5
    got = _canonical(ids[tm.faces], tm.visual.uv[tm.faces])
    want = _canonical(template.tris, template.uvs[triangulate(template.poly_uvs)])
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_allclose(got[1], want[1], atol=1e-6)


def test_read_obj_rejects_nan_and_bad_polygons(tmp_path):
    p = tmp_path / "nan.obj"
    p.write_text("v 0 0 0\nv 1 0 nan\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(BadInputError, match=r"nan.obj: vertex 1 is not finite"):
        read_obj(p)
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    with pytest.raises(BadInputError, match="does not exist"):
        read_obj(p)
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nv 2 2 0\nf 1 2 3 4 5\n")
    with pytest.raises(BadInputError, match="line 6: a polygon with 5 corners"):
        read_obj(p)
    with pytest.raises(MissingInputError, match="missing.obj: file not found"):
        read_obj(tmp_path / "missing.obj")


def test_failed_write_leaves_nothing(tmp_path):
    from facegen.core.errors import WriteError

    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(WriteError):
        write_obj(blocker / "head.obj", _mixed_mesh())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_fixed_lines_writes_what_percent_formatting_writes():
    from facegen.io.obj import fixed_lines

    rng = np.random.default_rng(3)
    for scale in (1e-7, 1e-2, 1.0, 150.0, 2e4, 3e6, 5e12):
        a = rng.normal(0.0, scale, (500, 3))
        a[:4] = [[0.0, -0.0, 1e-7], [-1e-7, 999.25, -1000.0], [5.0, -5.0, 0.5], [1e5, -99999.5, 7.0]]
        want = ("v %.6f %.6f %.6f\n" * len(a)) % tuple(a.ravel().tolist())
        assert fixed_lines("v", a).decode("ascii") == want, scale
    uv = np.round(rng.random((5000, 2)), 6) * 0.5  # halved 6-decimal UVs: ties at the 7th decimal
    assert fixed_lines("vt", uv).decode("ascii") == ("vt %.6f %.6f\n" * 5000) % tuple(uv.ravel().tolist())
    assert fixed_lines("v", np.zeros((0, 3))) == b""
    assert fixed_lines("v", np.array([[1e300, 0.0, 1.0]])) == b"v %.6f 0.000000 1.000000\n" % 1e300

