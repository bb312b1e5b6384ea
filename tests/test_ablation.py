"""The ablation suite, the linear baseline and the table, on the ICT template and the tiny model."""

import numpy as np
import pytest
from synthetic import tiny_dataset

from facegen.data import load_dataset
from facegen.shape.ablation import (
    LinearModel,
    PartPCAModel,
    _metrics,
    edit_suite,
    linear_edit,
    part_pca_edit,
    run_ablation,
    table_csv,
    table_markdown,
)
from facegen.shape.edit import EditOptions, Handle
from facegen.shape.load import load_shape_model
from facegen.shape.train import TrainConfig, train_shape


def test_the_suite_covers_every_part_with_interior_handles(template):
    suite = edit_suite(template)
    assert len(suite) >= 20
    assert {s.part for s in suite} == set(template.parts.names)
    for s in suite:
        v = s.handle.vertex
        assert template.parts.names[template.part_ids[v]] == s.part
        # At least two rings inside: no neighbour (or neighbour's neighbour) in another part.
        ring = template.adjacency[v].indices
        ring2 = np.unique(template.adjacency[ring].indices)
        assert (template.part_ids[ring2] == template.part_ids[v]).all()
        assert 5.9 <= np.linalg.norm(s.handle.displacement) <= 8.1
        paired = template.parts.paired[template.parts.index(s.part)]
        assert s.handle.symmetric == paired
        if paired:
            assert template.verts[v, 0] > 0
    assert edit_suite(template) == suite  # deterministic


def test_metrics_on_a_hand_made_case(template):
    face0 = np.zeros((template.n_verts, 3))
    face = face0.copy()
    nose = template.parts.vertices("nose")
    face[nose] += [0.0, 0.0, 2.0]  # the whole nose moves 2 mm
    face[template.parts.vertices("chin")[:10]] += [0.0, 3.0, 4.0]  # ten chin vertices move 5 mm
    v = int(nose[0])
    m = _metrics(template, face0, face, np.array([v]), np.array([[0.0, 0.0, 3.0]]), 0.1)
    assert m["delta_in"] == pytest.approx(2.0)
    assert m["delta_out"] == pytest.approx(50.0 / (template.n_verts - len(nose)))
    assert m["residual"] == pytest.approx(1.0)
    assert not m["peak_inside"]  # the chin moved most: a heat map peaking outside the nose
    face[v] += [0.0, 0.0, 6.0]
    assert _metrics(template, face0, face, np.array([v]), np.array([[0.0, 0.0, 3.0]]), 0.1)["peak_inside"]


def test_linear_edit_solves_the_regularized_least_squares(template):
    rng = np.random.default_rng(0)
    basis = np.linalg.qr(rng.normal(size=(3 * template.n_verts, 6)))[0].T
    lm = LinearModel(np.zeros((template.n_verts, 3)), basis)
    base = lm.decode(rng.normal(size=6))
    v = template.landmarks["nose_tip"]
    handle = Handle(v, displacement=(0.0, 0.0, 1.0))
    free = linear_edit(lm, template, base, [handle], w_reg=0.0)
    assert free["residual"] < 1e-6  # 6 components, 3 constraints: reachable exactly
    held = linear_edit(lm, template, base, [handle], w_reg=3.0)
    assert held["residual"] > free["residual"] and held["delta_out"] < free["delta_out"]
    # Against a brute-force solve of the same objective.
    c0 = lm.encode(base)
    a = lm.basis[:, 3 * v : 3 * v + 3].T
    others = np.delete(np.arange(template.n_verts), v)
    cols = (3 * others[:, None] + np.arange(3)).ravel()
    b_o = lm.basis[:, cols].T
    lhs = a.T @ a + 3.0 * b_o.T @ b_o / len(cols)
    dc = np.linalg.solve(lhs, a.T @ np.array([0.0, 0.0, 1.0]))
    face = lm.decode(c0 + dc)
    assert held["residual"] == pytest.approx(np.linalg.norm(face[v] - (lm.decode(c0)[v] + [0, 0, 1])), rel=1e-6)


def test_pca_reconstructs_its_training_faces(template):
    rng = np.random.default_rng(1)
    modes = rng.normal(size=(3, template.n_verts, 3))
    faces = template.verts + np.einsum("nk,kvc->nvc", rng.normal(size=(10, 3)), modes)
    lm = LinearModel.fit(faces, 3)
    np.testing.assert_allclose(lm.decode(lm.encode(faces[4])), faces[4], atol=1e-6)


def test_the_ablation_runs_every_method_on_the_tiny_model(tmp_path):
    data = tiny_dataset(tmp_path)
    train_shape(data, tmp_path / "m", config=TrainConfig(epochs=2, batch_size=4, warmup_steps=2,
                                                         checkpoint_minutes=0.0, threads=1), progress=False)
    ds = load_dataset(data)
    template = ds.template()
    model = load_shape_model(tmp_path / "m", template)
    rows = run_ablation(template, np.asarray(ds.vertices[20:22], np.float64), np.asarray(ds.vertices[:20]), model,
                        no_contrastive=model, options=EditOptions(iterations=3), progress=False,
                        variants=[("same model again", model)])
    assert [r["method"] for r in rows] == ["(a) full method", "(b) no regularization", "(c) global optimization",
                                           "(d) no contrastive loss", "same model again", "linear (PCA, least squares)",
                                           "part-based PCA (blended, least squares)"]
    assert all(r["edits"] == 2 * len(edit_suite(template)) for r in rows)
    assert all(0.0 <= r["peak_inside"] <= 1.0 and r["ratio"] == r["delta_out"] / r["delta_in"] for r in rows)
    # A variant is method (a) on its model: the same model gives the same row.
    assert {k: v for k, v in rows[4].items() if k not in ("method", "ms_per_edit")} == \
        {k: v for k, v in rows[0].items() if k not in ("method", "ms_per_edit")}
    md, csv = table_markdown(rows), table_csv(rows)
    assert md.count("\n") == 2 + len(rows) and csv.splitlines()[0].startswith("method,edits,delta_in")


def test_part_based_pca_moves_only_the_edited_part_and_its_band(tmp_path):
    from facegen.shape.mixing import blend_weights

    ds = load_dataset(tiny_dataset(tmp_path))
    template = ds.template()
    faces = np.asarray(ds.vertices, np.float64)
    blend = blend_weights(template.verts, template.part_ids, 2, band_mm=25.0)
    pm = PartPCAModel.fit(faces[:20], blend, (3, 3))
    # The tiny data has 4 modes; 3 per part nearly rebuild each face (well under its 3 mm bumps).
    base = faces[21]
    assert np.linalg.norm(pm.decode(pm.encode(base)) - base, axis=1).mean() < 0.5
    top = np.nonzero(template.part_ids == 1)[0]
    v = int(top[np.argmax(template.verts[top, 1])])
    handle = Handle(v, displacement=(0.0, 0.0, 2.0))
    free = part_pca_edit(pm, template, base, [handle], w_reg=0.0)
    held = part_pca_edit(pm, template, base, [handle], w_reg=3.0)
    assert free["residual"] < 1e-6  # 3 coefficients, 3 constraints
    assert held["residual"] > free["residual"] and held["delta_out"] < held["delta_in"]
    # Against a brute-force solve of the same objective over the top part's coefficients.
    a = pm.displacement(1)  # (3, 3V)
    face0 = pm.decode(pm.encode(base))
    others = np.delete(np.arange(template.n_verts), v)
    a_h, a_o = a[:, 3 * v : 3 * v + 3], a[:, (3 * others[:, None] + np.arange(3)).ravel()]
    lhs = a_h @ a_h.T + 3.0 * a_o @ a_o.T / a_o.shape[1]
    face = face0 + (np.linalg.solve(lhs, a_h @ np.array([0.0, 0.0, 2.0])) @ a).reshape(-1, 3)
    target = face0[v] + [0.0, 0.0, 2.0]
    assert held["residual"] == pytest.approx(np.linalg.norm(face[v] - target), rel=1e-6)
    # Nothing moves where the top part's blend weight is 0 (the bottom rows beyond the band).
    assert np.abs(a[:, np.repeat(blend[1] == 0, 3)]).max() == 0.0 and (blend[1] == 0).any()
