"""Stage I, step 12 (docs/stage1.md): the joint's states kept where the moving part does not
pass into the static part.

The frames cannot always tell a lid that closes onto its base from one that goes on through
it (seen from above, the lid's last degrees change the picture little), nor a drawer flush
with its carcass from one pushed a few millimetres into it; nothing in the per-frame losses
knows that solids do not overlap. The object's mesh does: split by the labels into its static
and moving parts (``export.articulated.split_mesh``), the moving part's surface points (its
Gaussians' centres) are moved along the joint and their signed distance to the static mesh
taken (libigl, ``stage2.sdf.mesh_signed_distance``). A state is free when the share of those
points deeper than ``bound_margin_m`` inside the static part exceeds that at rest by at most
``bound_max_share`` (at rest a hinge's leaf may already touch its frame). A hinged part's
points within ``bound_outer`` of its farthest from the axis are left out: there a pivot a
centimetre off buries them as deep as the state would (laptop_1's lid, pivot 0.8 cm off,
reaches 3 mm into the base near the hinge 15 deg before the lid meets it). From rest each way,
up to the furthest state the joint reaches, the first state that is not free bounds the
range, and the states beyond it are set to the bound: the lid rests on its base.
"""

from __future__ import annotations

import numpy as np

from arthoi.config import Stage1Config
from arthoi.stage1.joint import Joint, with_states


def buried_share(static_mesh, points: np.ndarray, joint: Joint, states: np.ndarray,
                 margin: float) -> np.ndarray:
    """[K] share of the moving part's points [N, 3] (world, at rest) deeper than ``margin``
    (m) inside ``static_mesh`` with the part at each state of ``states`` [K]."""
    from arthoi.stage2.sdf import mesh_signed_distance

    P = with_states(joint, np.atleast_1d(states)).poses
    moved = np.einsum("kij,nj->kni", P[:, :3, :3], points) + P[:, None, :3, 3]
    d = mesh_signed_distance(static_mesh.vertices, static_mesh.faces, moved.reshape(-1, 3))
    return (d.reshape(len(P), len(points)) < -margin).mean(1)


def free_range(static_mesh, points: np.ndarray, joint: Joint, c: Stage1Config
               ) -> tuple[tuple[float, float], dict]:
    """The range (lo <= 0 <= hi; +-inf where unbounded) of states of ``joint`` in which its
    moving part's points [N, 3] do not pass into ``static_mesh``, searched from rest up to
    the furthest state the joint reaches each way (steps of ``bound_step_deg`` /
    ``bound_step_m``, then bisection to a sixty-fourth of a step). Returns (range,
    evidence: the share buried at rest and the range, None where unbounded)."""
    rest = float(buried_share(static_mesh, points, joint, np.zeros(1), c.bound_margin_m)[0])
    step = np.deg2rad(c.bound_step_deg) if joint.type == "revolute" else c.bound_step_m

    def free(s: np.ndarray) -> np.ndarray:
        return buried_share(static_mesh, points, joint, s, c.bound_margin_m) \
            <= rest + c.bound_max_share

    bounds = [-np.inf, np.inf]
    for k, reach in ((0, -float(joint.states.min())), (1, float(joint.states.max()))):
        if reach <= 0:
            continue
        sign = 1.0 if k else -1.0
        grid = sign * step * np.arange(1, int(np.ceil(reach / step)) + 1)
        ok = free(grid)
        if ok.all():
            continue
        first = int(np.argmin(ok))
        a, b = (grid[first - 1] if first else 0.0), grid[first]  # free, not free
        for _ in range(6):
            m = 0.5 * (a + b)
            a, b = (m, b) if free(np.array([m]))[0] else (a, m)
        bounds[k] = float(a)
    # JSON has no infinity: an unbounded side is null in the evidence.
    return (bounds[0], bounds[1]), {"rest_buried_share": rest,
                                    "range": [b if np.isfinite(b) else None for b in bounds]}


def bound_states(joint: Joint, mesh, means: np.ndarray, labels: np.ndarray,
                 c: Stage1Config) -> tuple[Joint, dict]:
    """``joint`` (revolute or prismatic) with its states clamped to the :func:`free_range` of
    its moving part (the Gaussians ``labels`` [N] of ``means`` [N, 3], world; of a hinged
    part the outer ones) against the rest of ``mesh``; the evidence gives the range and how
    many frames it changed. Without a mesh, a static or a moving part, or with
    ``state_bound`` off, the joint is returned as it is."""
    from arthoi.export.articulated import split_mesh

    if mesh is None or not c.state_bound or joint.type not in ("revolute", "prismatic"):
        return joint, {"applied": False}
    static, moving = split_mesh(mesh, means, labels)
    pts = means[labels]
    if joint.type == "revolute" and len(pts):
        v = pts - joint.pivot
        r = np.linalg.norm(v - (v @ joint.axis)[:, None] * joint.axis, axis=1)
        pts = pts[r > c.bound_outer * r.max()]
    if static is None or moving is None or len(pts) == 0:
        return joint, {"applied": False}
    pts = pts[np.linspace(0, len(pts) - 1, min(len(pts), c.bound_points)).astype(int)]
    (lo, hi), ev = free_range(static, pts, joint, c)
    states = np.clip(joint.states, lo, hi)
    changed = int((states != joint.states).sum())
    ev.update(applied=True, frames_changed=changed)
    return (with_states(joint, states) if changed else joint), ev


__all__ = ["bound_states", "buried_share", "free_range"]
