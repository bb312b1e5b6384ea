"""Tiny synthetic meshes for tests."""

import numpy as np


def grid_mesh(n: int = 6, quads: bool = True):
    """A small (n x n vertex) planar grid in mm with UVs: verts (n*n, 3), polys (F, 4), uvs."""
    ys, xs = np.mgrid[0:n, 0:n]
    verts = np.stack([xs.ravel() - (n - 1) / 2, ys.ravel(), np.zeros(n * n)], 1) * 10.0
    polys = []
    for r in range(n - 1):
        for c in range(n - 1):
            a = r * n + c
            polys.append([a, a + 1, a + n + 1, a + n])
    polys = np.array(polys)
    if not quads:
        polys = np.concatenate([np.c_[polys[:, :3], -np.ones(len(polys), int)],
                                np.c_[polys[:, [0, 2, 3]], -np.ones(len(polys), int)]])
    uvs = np.stack([xs.ravel() / (n - 1), ys.ravel() / (n - 1)], 1)
    return verts, polys, uvs


def tiny_dataset(folder, count: int = 24, n: int = 12, seed: int = 0):
    """A studio-template dataset on an n x n grid with two parts (bottom rows, top rows).

    Faces are the grid plus smooth random bumps in z (a few mm). Returns the dataset path.
    """
    from pathlib import Path

    from facegen.data import import_scans
    from facegen.io.obj import PolyMesh, write_obj
    from facegen.template.parts import Parts, save_parts

    folder = Path(folder)
    verts, polys, uvs = grid_mesh(n)
    folder.mkdir(parents=True, exist_ok=True)
    write_obj(folder / "tiny.obj", PolyMesh(verts=verts, polys=polys, uvs=uvs, poly_uvs=polys))
    ids = (verts[:, 1] >= verts[:, 1].mean()).astype(int)
    save_parts(folder / "tiny_parts.yaml", Parts(names=("bottom", "top"), paired=(False, False), part_ids=ids))
    scans = folder / "scans"
    scans.mkdir(exist_ok=True)
    rng = np.random.default_rng(seed)
    x, y = verts[:, 0] / 50.0, verts[:, 1] / 50.0
    for i in range(count):
        a = rng.normal(size=4) * 3.0
        bump = a[0] * np.sin(2 * x + a[3]) + a[1] * np.cos(3 * y) + a[2] * x * y
        face = verts.copy()
        face[:, 2] += bump
        write_obj(scans / f"face_{i:03d}.obj", PolyMesh(verts=face, polys=polys))
    import_scans(scans, folder / "data", template_mesh=folder / "tiny.obj", parts=folder / "tiny_parts.yaml",
                 progress=False)
    return folder / "data"


def tiny_trained_model(folder, epochs: int = 4):
    """Train the tiny grid model in ``folder``: (model, template, dataset path)."""
    from pathlib import Path

    from facegen.data import load_dataset
    from facegen.shape.load import load_shape_model
    from facegen.shape.train import TrainConfig, train_shape

    folder = Path(folder)
    data = tiny_dataset(folder)
    train_shape(data, folder / "model", config=TrainConfig(epochs=epochs, batch_size=4, warmup_steps=2,
                                                            checkpoint_minutes=0.0, threads=1), progress=False)
    template = load_dataset(data).template()
    return load_shape_model(folder / "model", template), template, data
