"""The fidelity measures of facegen.shape.fidelity on the tiny grid template (issue 18)."""

import numpy as np
import pytest
from synthetic import tiny_dataset

from facegen.data import load_dataset
from facegen.io.kit import IdentityBasis
from facegen.shape.fidelity import PCA, identity_fit, roughness, umbrella_operator, vertex_errors


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    ds = load_dataset(tiny_dataset(tmp_path_factory.mktemp("fidelity")))
    return ds, ds.template()


def test_identity_fit_recovers_the_weights_and_their_spread(tiny):
    _, template = tiny
    rng = np.random.default_rng(0)
    modes = rng.standard_normal((5, template.n_verts, 3))
    basis = IdentityBasis(neutral=template.verts.astype(np.float64), modes=modes)
    w = rng.standard_normal((40, 5))
    np.testing.assert_allclose(identity_fit(basis, basis.shapes(w)), w, atol=1e-9)
    # Faces shrunk towards the neutral (a model with damped modes) show it in the std.
    damped = identity_fit(basis, basis.shapes(0.7 * w))
    assert damped.std() == pytest.approx(0.7 * w.std(), rel=1e-9)


def test_roughness_sees_lumps_not_smooth_displacements(tiny):
    _, template = tiny
    op = umbrella_operator(template)
    mean = template.verts.astype(np.float64)
    assert roughness(op, mean[None], mean) == 0.0
    # A displacement constant over the mesh is invisible to the umbrella operator; a one-vertex
    # lump is not.
    assert roughness(op, (mean + [0.0, 0.0, 2.0])[None], mean) == pytest.approx(0.0, abs=1e-12)
    lump = mean.copy()
    lump[template.n_verts // 2, 2] += 2.0
    assert roughness(op, lump[None], mean) > 0.01


def test_pca_rebuilds_faces_inside_its_span(tiny):
    ds, _ = tiny
    faces = np.asarray(ds.vertices, np.float64)
    full = PCA.fit(faces, len(faces))
    assert vertex_errors(full.reconstruct(faces), faces).max() < 1e-6
    small = PCA.fit(faces, 2)
    assert vertex_errors(small.reconstruct(faces), faces).mean() > 0.0
