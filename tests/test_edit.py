"""Local latent editing on the tiny grid model (the reference optimizer of eq. 2.7)."""

import numpy as np
import pytest
import torch
from synthetic import tiny_trained_model

from facegen.core.errors import BadInputError
from facegen.shape.edit import EditOptions, Handle, edit, edit_sequence, edited_parts, resolve_handles


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    model, template, _ = tiny_trained_model(tmp_path_factory.mktemp("edit"))
    return model, template


def _top_vertex(template):
    top = np.nonzero(template.part_ids == template.parts.index("top"))[0]
    return int(top[np.argmax(template.verts[top, 1])])


def test_symmetric_handle_adds_the_mirrored_displacement(tiny_model):
    _, template = tiny_model
    v = _top_vertex(template)
    if template.mirror[v] == v:
        v = int(v - 1)
    verts = template.verts
    idx, targets = resolve_handles(template, [Handle(v, displacement=(2.0, 1.0, 3.0), symmetric=True)], verts)
    m = template.mirror[v]
    assert idx.tolist() == [v, m]
    np.testing.assert_allclose(targets[1] - verts[m], [-2.0, 1.0, 3.0])


def test_absolute_target_and_landmark_handles(tiny_model):
    _, template = tiny_model
    idx, targets = resolve_handles(template, [Handle(3, target=(1.0, 2.0, 3.0))], template.verts)
    assert idx.tolist() == [3] and targets.tolist() == [[1.0, 2.0, 3.0]]
    with pytest.raises(BadInputError, match="unknown landmark 'nose_tip'"):
        resolve_handles(template, [Handle("nose_tip", displacement=(0, 0, 1))], template.verts)
    with pytest.raises(BadInputError, match="vertex 10000 does not exist"):
        resolve_handles(template, [Handle(10000, displacement=(0, 0, 1))], template.verts)


@pytest.mark.parametrize("bad", [dict(), dict(displacement=(0, 0, 1), target=(0, 0, 0)),
                                 dict(displacement=(0, float("nan"), 1)), dict(target=(1, 2))])
def test_handle_grammar_refuses_bad_values(bad):
    with pytest.raises(BadInputError):
        Handle(0, **bad)


def test_part_detection(tiny_model):
    _, template = tiny_model
    top, bottom = template.parts.vertices("top")[0], template.parts.vertices("bottom")[0]
    assert edited_parts(template, np.array([top])) == ("top",)
    assert edited_parts(template, np.array([top, bottom])) == ("bottom", "top")


def test_only_the_chosen_sub_latent_changes(tiny_model):
    model, template = tiny_model
    z = np.zeros(model.config.latent_size, np.float32)
    result = edit(model, template, z, [Handle(_top_vertex(template), displacement=(0, 0, 4.0))], EditOptions(iterations=20))
    top = model.config.part_slices()[template.parts.index("top")]
    changed = np.nonzero(result.z != z)[0]
    assert changed.size and changed.min() >= top.start and changed.max() < top.stop
    assert result.parts == ("top",)
    glob = edit(model, template, z, [Handle(_top_vertex(template), displacement=(0, 0, 4.0))],
                EditOptions(iterations=20, scope="global"))
    assert np.any(glob.z[: top.start] != 0) or np.any(glob.z[top.stop:] != 0)


def test_metrics_on_a_hand_made_case(tiny_model):
    """Zero iterations: nothing moves, the residual is the whole requested displacement."""
    model, template = tiny_model
    z = np.zeros(model.config.latent_size, np.float32)
    result = edit(model, template, z, [Handle(_top_vertex(template), displacement=(0, 3.0, 4.0))],
                  EditOptions(iterations=0))
    assert result.delta_in == 0.0 and result.delta_out == 0.0
    assert result.residual == pytest.approx(5.0, abs=1e-4)


def test_optimization_reduces_the_loss_and_sequences_chain(tiny_model):
    model, template = tiny_model
    z = np.zeros(model.config.latent_size, np.float32)
    v = _top_vertex(template)
    results = edit_sequence(model, template, z, [[Handle(v, displacement=(0, 0, 3.0))],
                                                [Handle(v, displacement=(0, 0, -1.0))]], EditOptions(iterations=30))
    first, second = results
    assert first.losses[-1] < first.losses[0]
    assert first.residual < 3.0
    # The second edit starts from the first one's face.
    np.testing.assert_allclose(second.targets[0], first.verts[v] + [0, 0, -1.0], atol=1e-4)


def test_a_mirrored_handle_on_the_mid_plane_is_refused(template):
    """docs/editing.md: a mid-plane vertex is its own mirror, so a symmetric handle on it would be two
    handles on one vertex; resolve_handles refuses it like the recipe parser does (the ICT template:
    the tiny grid has no vertex on x = 0)."""
    tip = template.vertex("nose_tip")
    assert template.mirror[tip] == tip
    for vertex in ("nose_tip", tip):
        with pytest.raises(BadInputError, match=f"key 'symmetric': vertex {tip} lies on the mid-plane"):
            resolve_handles(template, [Handle(vertex, displacement=(0, 0, 1.0), symmetric=True)], template.verts)
    idx, _ = resolve_handles(template, [Handle("nose_tip", displacement=(0, 0, 1.0))], template.verts)
    assert idx.tolist() == [tip]


@pytest.mark.parametrize("solver", ["local", "adam"])
def test_chained_edits_keep_earlier_handles_in_place(tiny_model, solver):
    """Each edit of a chain starts from the previous result, and the vertices the earlier edits
    dragged are pinned where those edits left them (keep_handles, the default)."""
    model, template = tiny_model
    z = np.zeros(model.config.latent_size, np.float32)
    top = np.nonzero(template.part_ids == template.parts.index("top"))[0]
    v = _top_vertex(template)
    w = int(top[np.argmin(np.linalg.norm(template.verts[top] - template.verts[v] - [0, -20.0, 0], axis=1))])
    edits = [[Handle(v, displacement=(0, 0, 3.0))], [Handle(w, displacement=(0, 0, -3.0))]]
    options = EditOptions(solver=solver)
    kept = edit_sequence(model, template, z, edits, options)
    loose = edit_sequence(model, template, z, edits, options, keep_handles=False)
    assert kept[1].pinned.tolist() == [v] and loose[1].pinned.size == 0
    # the second edit starts from the first one's face, and its own handle still gets there
    np.testing.assert_allclose(kept[1].targets[0], kept[0].verts[w] + [0, 0, -3.0], atol=1e-4)
    np.testing.assert_allclose(kept[1].verts[v], kept[0].verts[v], atol=0.25)
    drift_loose = np.linalg.norm(loose[1].verts[v] - loose[0].verts[v])
    assert kept[1].pin_drift < 0.5 * drift_loose
    assert kept[1].residual < 1.5


def test_default_solver_on_the_shipped_model_is_no_worse_than_adam(template):
    """The default `local` solver on the shipped model: three mirrored drags (a hand-made
    subset of benchmarks/edit_quality.py) end at most 2 % above the thesis's 50 Adam
    iterations' eq. 2.7 loss, with less movement outside the part, only the dragged part's
    sub-latent changed."""
    from facegen.shape.load import load_shape_model

    model = load_shape_model("shape-ict", template)
    z = (0.5 * np.random.default_rng(0).normal(size=model.config.latent_size)).astype(np.float32)
    with torch.no_grad():
        face0 = model.decode(torch.as_tensor(z)[None])[0].numpy().astype(np.float64)
    for name, d in [("mouth_corner_left", (1.5, 1.0, 2.0)), ("eye_left_outer_corner", (1.0, 1.5, 0.0)),
                    ("nostril_left_outer", (3.0, 0.0, 0.0))]:
        handles = [Handle(name, displacement=d, symmetric=True)]
        local = edit(model, template, z, handles, EditOptions())
        adam = edit(model, template, z, handles, EditOptions(solver="adam"))
        assert local.parts == adam.parts
        assert _eq27(local, face0) <= 1.02 * _eq27(adam, face0)
        assert local.delta_out <= adam.delta_out and local.residual <= adam.residual
        part = model.config.part_slices()[template.parts.index(local.parts[0])]
        changed = np.nonzero(local.z != z)[0]
        assert changed.size and changed.min() >= part.start and changed.max() < part.stop


def _eq27(result, face0, w_reg=3.0):
    others = np.ones(len(face0), bool)
    others[result.vertices] = False
    return float(np.linalg.norm(result.verts[result.vertices] - result.targets, axis=1).mean()
                 + w_reg * np.abs(result.verts[others] - face0[others]).mean())
