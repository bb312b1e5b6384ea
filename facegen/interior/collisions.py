"""Collision resolution (complete_head(resolve=True)): after placement each eyeball moves back
along its gaze axis, and the teeth with the gums and tongue move in the mid-sagittal plane (never
forward), just far enough that no eyelid / lip vertex is more than RESOLVE_TARGET_MM inside them
(the kit's own neutral has its lid margins 0.59 mm inside the sclera; decoded faces up to 2.7 mm).
Depth comes from densely sampled shells of the rigid pieces in their own frame. Where the teeth
cannot go far enough, the lip vertices still inside a tooth (exact test) are pushed out.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..io import kit
from .contacts import bodies, depths_inside, rim_vertices, skin_adjacency
from .model import InteriorModel

# An eyeball retreats along its gaze axis, the teeth with the gums and tongue backwards (-z of
# the upper teeth), until no eyelid / lip vertex is deeper than this inside (the kit's own
# neutral has its lid margins 0.59 mm inside), by at most MAX_RETREAT_MM.
RESOLVE_TARGET_MM = 0.25
MAX_RETREAT_MM = 4.0
RESOLVE_ITERATIONS = 12  # projection steps per piece
PUSH_PASSES = 6  # lip push passes (each re-tests the lips it moved)
LIP_CLEARANCE_MM = 0.1  # where lips are pushed out of a tooth, they end this far outside it
# The lip push's exact inside test looks only at lip vertices whose shell depth is above
# RESOLVE_TARGET_MM - LIP_SCREEN_MM: over 200 decoded heads the shell depth was at most 0.023 mm
# below the exact depth of a vertex inside a tooth, so the rest cannot be deeper than the target.
LIP_SCREEN_MM = 0.25
SHELL_SPACING_MM = 0.2  # surface sampling of the rigid pieces for the fast depth test
BOUND_SLACK_MM = 0.1  # how much more than the piece's own move a sampled depth may change by
CUTOFF_NEAR_MM = 8.0  # a point farther from a shell is outside (depth -inf): no retreat brings it in


def resolve_collisions(model: InteriorModel, verts: np.ndarray, rigid: dict) -> tuple[dict, float]:
    """Retreat the rigid pieces (:func:`retreat_pieces`), then push out the lips the teeth could
    not clear (:func:`push_lips_out`). Changes ``verts`` and ``rigid`` {name: (R, t)} in place;
    returns ({rim: retreat mm}, the largest lip move, mm)."""
    retreat, near_lips = retreat_pieces(model, verts, rigid)
    return retreat, push_lips_out(model, verts, near_lips)


@dataclass(frozen=True, eq=False)
class Shell:
    """A rigid piece's closed surface, densely sampled, in the kit's neutral frame."""

    tree: cKDTree
    points: np.ndarray
    normals: np.ndarray  # outward

    def depth(self, local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed depth of each point (neutral frame) along the nearest sample's outward normal
        (> 0 inside, -inf farther than CUTOFF_NEAR_MM from the surface) and that normal."""
        _, j = self.tree.query(local, distance_upper_bound=CUTOFF_NEAR_MM)
        ok = j < len(self.points)
        out = np.full(len(local), -np.inf)
        normal = np.zeros((len(local), 3))
        jj = j[ok]
        out[ok] = ((self.points[jj] - local[ok]) * self.normals[jj]).sum(1)
        normal[ok] = self.normals[jj]
        return out, normal


@functools.lru_cache(maxsize=4)
def shells(model: InteriorModel) -> dict:
    """{rigid piece: Shell}: its closed bodies sampled every SHELL_SPACING_MM (seeded, so every
    process gets the same samples), for retreat_pieces' fast depth test."""
    rng = np.random.default_rng(0)
    out = {}
    for g in model.rigid:
        pts, nrm = [], []
        for tri_idx in bodies(model, g.name):
            t = model.neutral[tri_idx]
            cross = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
            area = 0.5 * np.linalg.norm(cross, axis=1)
            n = np.maximum(1, np.ceil(area / SHELL_SPACING_MM**2)).astype(np.int64)
            which = np.repeat(np.arange(len(t)), n)
            r1, r2 = rng.random(len(which)), rng.random(len(which))
            flip = r1 + r2 > 1
            r1, r2 = np.where(flip, 1 - r1, r1), np.where(flip, 1 - r2, r2)
            tw = t[which]
            pts.append(tw[:, 0] + r1[:, None] * (tw[:, 1] - tw[:, 0]) + r2[:, None] * (tw[:, 2] - tw[:, 0]))
            nrm.append((cross / np.maximum(2 * area, 1e-12)[:, None])[which])
        p = np.concatenate(pts)
        # Big sliding-midpoint leaves: 1.5-2.5x faster queries than the default tree on these
        # dense surface samples (lips facing the concave dental arch visit many leaves).
        tree = cKDTree(p, leafsize=64, balanced_tree=False, compact_nodes=False)
        out[g.name] = Shell(tree=tree, points=p, normals=np.concatenate(nrm))
    return out


def _retreat_groups(model: InteriorModel):
    """(rim, rigid pieces tested, extra vertices moved with them, allowed motion)."""
    gums = model.component("gums_tongue").vertex_range
    return (
        ("eyelids_left", ("eyeball_left",), None, "eye_left"),
        ("eyelids_right", ("eyeball_right",), None, "eye_right"),
        ("lips", ("teeth_upper", "teeth_lower"), gums, "sagittal"),
    )


def retreat_pieces(model: InteriorModel, verts: np.ndarray, rigid: dict) -> tuple[dict, np.ndarray | None]:
    """Move each eyeball back along its gaze axis, and the teeth (with the gums and tongue) in
    the mid-sagittal plane but never forward, so no rim vertex is deeper inside them than
    RESOLVE_TARGET_MM; at most MAX_RETREAT_MM. Inequality constraints depth_i + n_i . tau <=
    target, linearized at the nearest shell sample, solved by cyclic projection on the worst one.

    Returns ({rim: retreat mm}, the positions in the lip rim whose shell depth at the teeth's
    final place is above RESOLVE_TARGET_MM - LIP_SCREEN_MM, or None where that place was not
    measured): the only lip vertices push_lips_out's exact test has to look at."""
    shell = shells(model)
    rim = rim_vertices(model, 3)
    pieces = {g.name: g for g in model.rigid}
    out = {}
    near_lips = None
    for rim_name, names, extra, motion in _retreat_groups(model):
        pts = verts[rim[rim_name]]
        if motion == "sagittal":
            r_up = rigid["teeth_upper"][0]
            back, side_axis = -r_up[:, 2], r_up[:, 0]
        else:
            side = motion.split("_")[1]
            back, side_axis = -(rigid[f"eyeball_{side}"][0] @ model.eye_axes[side]), None
        tau = np.zeros(3)
        # Only points that are inside or near the surface at the start can end up inside after a
        # move of at most MAX_RETREAT_MM; the rest are not queried again. Later queries skip the
        # points that cannot matter: a point's depth changes by at most about the distance the
        # piece moved since it was last measured (BOUND_SLACK_MM for the sampled shell), so one
        # whose bound stays at or below ``floor`` cannot be the worst, nor near the lips' target.
        floor = RESOLVE_TARGET_MM - (LIP_SCREEN_MM if rim_name == "lips" else 0.0)
        keep, last, normals, at = {}, {}, {}, {}
        for name in names:
            r, t = rigid[name]
            depth, normal = shell[name].depth((pts - t) @ r)
            keep[name] = np.nonzero(depth > -(MAX_RETREAT_MM if motion == "sagittal" else 0.0) - 0.5)[0]
            last[name], normals[name] = depth[keep[name]], normal[keep[name]]
            at[name] = np.zeros((len(keep[name]), 3))
        measured: tuple[np.ndarray, dict[str, np.ndarray]] | None = None  # (tau, {piece: depth of its kept points, -inf where below floor}) of the last look
        for _ in range(RESOLVE_ITERATIONS):
            worst, worst_n = 0.0, None
            measured = (tau.copy(), {})
            for name in names:
                if not len(keep[name]):
                    continue
                r, t = rigid[name]
                moved = np.linalg.norm(at[name] - tau, axis=1)
                ask = np.nonzero(moved > 0)[0]
                ask = ask[last[name][ask] + moved[ask] + BOUND_SLACK_MM > floor]
                if len(ask):
                    local = (pts[keep[name][ask]] - (t + tau)) @ r  # head = r x0 + t  ->  x0 = r^T (head - t)
                    last[name][ask], normals[name][ask] = shell[name].depth(local)
                    at[name][ask] = tau
                depth = np.where(moved > 0, -np.inf, last[name])
                depth[ask] = last[name][ask]
                measured[1][name] = depth
                k = int(np.argmax(depth))
                if depth[k] > worst:
                    worst, worst_n = float(depth[k]), r @ normals[name][k]
            if worst <= RESOLVE_TARGET_MM:
                break
            step = worst - RESOLVE_TARGET_MM + 0.02
            assert worst_n is not None  # set with worst, which is above the target here
            if side_axis is None:
                tau = tau + step * back  # from below: a rim point's depth falls at most 1:1
            else:
                g = -worst_n + (worst_n @ side_axis) * side_axis  # the exit direction, in the sagittal plane
                if g @ back < 0:  # never forward
                    g = g - (g @ back) * back
                gain = float(g @ -worst_n)
                if gain < 0.05:
                    g, gain = back, max(float(back @ -worst_n), 0.2)
                tau = tau + step * g / gain
            length = float(np.linalg.norm(tau))
            if length > MAX_RETREAT_MM:
                tau *= MAX_RETREAT_MM / length
                break
        if tau.any():
            for name in names:
                r, t = rigid[name]
                verts[pieces[name].index] += tau
                rigid[name] = (r, t + tau)
            if extra is not None:
                verts[extra[0] : extra[1] + 1] += tau
        out[rim_name] = float(np.linalg.norm(tau))
        if rim_name == "lips" and measured is not None and np.array_equal(measured[0], tau):
            near = [keep[name][depth > RESOLVE_TARGET_MM - LIP_SCREEN_MM] for name, depth in measured[1].items()]
            near_lips = np.unique(np.concatenate(near)) if near else np.zeros(0, np.int64)
    return out, near_lips


def push_lips_out(model: InteriorModel, verts: np.ndarray, near: np.ndarray | None = None) -> float:
    """The last step of collision resolution, for the few heads where moving the teeth back by
    MAX_RETREAT_MM is not enough (lips drawn far behind the fitted teeth): lip vertices still
    deeper than RESOLVE_TARGET_MM inside a tooth (exact test) move out through the tooth's
    nearest surface to LIP_CLEARANCE_MM outside it, their neighbours one and two rings out by
    half and a quarter of the mean move of their moved neighbours, so the lip stays smooth.
    Changes the skin (and the twin vertices on it) in place; returns the largest move, mm.

    ``near``: positions in the lip rim that can be inside at all (from retreat_pieces' shell depths);
    the first pass tests only those, the later ones (after a push) every lip vertex."""
    rim = rim_vertices(model, 3)["lips"]
    teeth = ("teeth_upper", "teeth_lower")
    adj = skin_adjacency(model)
    moved = 0.0
    for step in range(PUSH_PASSES):
        pts = verts[rim]
        if step == 0 and near is not None:
            depth, exit_ = np.zeros(len(rim)), pts.copy()
            if len(near):
                depth[near], exit_[near] = depths_inside(model, verts, pts[near], teeth)
        else:
            depth, exit_ = depths_inside(model, verts, pts, teeth)
        bad = depth > RESOLVE_TARGET_MM
        if not bad.any():
            break
        out_dir = (exit_[bad] - pts[bad]) / depth[bad, None]
        push = np.zeros((kit.SKIN_VERTS, 3))
        push[rim[bad]] = exit_[bad] - pts[bad] + LIP_CLEARANCE_MM * out_dir
        fixed = np.zeros(kit.SKIN_VERTS, bool)
        fixed[rim[bad]] = True
        for share in (0.5, 0.25):
            count = adj @ fixed.astype(np.float64)
            ring = (count > 0) & ~fixed
            push[ring] = share * (adj @ push)[ring] / count[ring, None]
            fixed |= ring
        verts[: kit.SKIN_VERTS] += push
        moved = max(moved, float(np.linalg.norm(push, axis=1).max()))
    verts[model.twins] = verts[model.twin_skin]
    return moved
