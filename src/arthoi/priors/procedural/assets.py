"""Procedural articulated objects of seven categories, randomised by seed.

World frame: z up, floor at z = 0, the object's front plane at y = 0 facing +y (where the person
stands), centred on x = 0. Joint state 0 is closed (revolute: angle 0; prismatic: 0 m); positive
states open. All primitives are given at state 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from arthoi.geometry import axis_angle_matrix, make_se3, prismatic_pose, revolute_pose
from arthoi.priors.procedural import textures as tx
from arthoi.priors.procedural.primitives import Primitive
from arthoi.priors.procedural.textures import Material


@dataclass
class Grasp:
    """Where a hand holds the moving part, at state 0 (world frame).

    Attributes:
        side: "left" or "right".
        point: [3] where the palm surface should touch (on the handle's outer surface).
        normal: [3] unit direction from the handle towards the palm (palm faces -normal).
        bar_axis: [3] unit direction of the handle bar (the fingers lie across it).
        wraps: the fingers close around a bar (False: the palm pushes flat on a surface; the
            solver then holds palm and fingers along it, or the fingertips dig in).
    """

    side: str
    point: np.ndarray
    normal: np.ndarray
    bar_axis: np.ndarray
    wraps: bool = True


@dataclass
class ProceduralObject:
    category: str
    joint_type: str  # "revolute" | "prismatic" | "free"
    axis: np.ndarray
    pivot: np.ndarray
    limits: tuple[float, float]
    primitives: list[Primitive]
    materials: dict[str, Material]
    grasps: list[Grasp]
    support: list[Primitive] = field(default_factory=list)  # static environment (table)
    front_y: float = 0.0
    extent_x: tuple[float, float] = (-0.5, 0.5)

    def part_pose(self, state: float) -> np.ndarray:
        """[4, 4] motion of the moving part from state 0 to ``state``: x(s) = P(s) x(0)."""
        if self.joint_type == "revolute":
            return revolute_pose(self.axis, self.pivot, state)
        return prismatic_pose(self.axis, state)

    @property
    def moving(self) -> list[Primitive]:
        return [p for p in self.primitives if p.moving]

    @property
    def handle_primitives(self) -> list[Primitive]:
        return [p for p in self.primitives if p.role == "handle"]


def _box(size, center, material, moving=False, role="", R=None) -> Primitive:
    return Primitive("box", np.asarray(size, float), make_se3(np.eye(3) if R is None else R,
                                                               np.asarray(center, float)),
                     material, moving, role)


def _cyl(radius, length, center, axis, material, moving=False, role="") -> Primitive:
    """Cylinder of ``radius`` and ``length`` along world ``axis`` ("x", "y" or "z")."""
    R = {"z": np.eye(3), "y": axis_angle_matrix([1, 0, 0], -np.pi / 2),
         "x": axis_angle_matrix([0, 1, 0], np.pi / 2)}[axis]
    return Primitive("cylinder", np.array([2 * radius, 2 * radius, length]),
                     make_se3(R, np.asarray(center, float)), material, moving, role)


def _carcass(W, D, H, z0, tk, mat, inner, shelves=0, rng=None) -> list[Primitive]:
    """Open-fronted box: sides, top, bottom and back panels, front plane at y = 0."""
    p = [
        _box([tk, D, H], [-W / 2 + tk / 2, -D / 2, z0 + H / 2], mat),
        _box([tk, D, H], [W / 2 - tk / 2, -D / 2, z0 + H / 2], mat),
        _box([W - 2 * tk, D, tk], [0, -D / 2, z0 + H - tk / 2], mat),
        _box([W - 2 * tk, D, tk], [0, -D / 2, z0 + tk / 2], mat),
        _box([W - 2 * tk, tk, H - 2 * tk], [0, -D + tk / 2, z0 + H / 2], inner),
    ]
    for k in range(shelves):
        z = z0 + H * (k + 1) / (shelves + 1)
        p.append(_box([W - 2 * tk, D - tk - 0.03, tk], [0, -(D - tk) / 2 - 0.015, z], inner))
    return p


def _bar_handle(center, length, vertical, standoff, mat, thickness=0.014) -> list[Primitive]:
    """A bar handle on a front (+y) face: the bar plus two posts back to the face."""
    c = np.asarray(center, float)
    bar = [thickness, thickness, length] if vertical else [length, thickness, thickness]
    parts = [_box(bar, c + [0, standoff, 0], mat, True, "handle")]
    for s in (-1, 1):
        off = np.array([0, 0, s * (length / 2 - 0.015)]) if vertical else np.array(
            [s * (length / 2 - 0.015), 0, 0])
        parts.append(_box([0.012, standoff, 0.012], c + off + [0, standoff / 2 - 0.004, 0], mat,
                          True, "handle_post"))
    return parts


def _bar_grasp(side: str, bar_center, standoff, thickness, normal, vertical=True) -> Grasp:
    """Hold a bar handle with the palm on the bar's face that looks along ``normal`` (its
    outer face, +y at state 0): the fingers lie across the bar and curl round it."""
    normal = np.asarray(normal, float)
    centre = np.asarray(bar_center, float) + [0, standoff, 0]
    return Grasp(side, centre + normal * thickness / 2, normal,
                 np.array([0.0, 0.0, 1.0]) if vertical else np.array([1.0, 0.0, 0.0]))


def _hinged_door_object(category, rng, W, D, H, z0, door_h, door_z0, materials, body_mat,
                        inner_mat, door_mat, handle_mat, shelves, range_deg, handle_z,
                        handle_len, door_w=None, door_x0=None, extra=(),
                        hinge_at_min_x=None) -> ProceduralObject:
    tk = 0.018
    prims = _carcass(W, D, H, z0, tk, body_mat, inner_mat, shelves=shelves)
    prims += list(extra)
    door_w = door_w if door_w is not None else W - 0.004
    door_x0 = door_x0 if door_x0 is not None else -door_w / 2
    if hinge_at_min_x is None:
        hinge_at_min_x = bool(rng.random() < 0.5)
    td = 0.022
    door_c = [door_x0 + door_w / 2, td / 2, door_z0 + door_h / 2]
    prims.append(_box([door_w, td, door_h], door_c, door_mat, True, "door"))
    if hinge_at_min_x:
        x_h, e = door_x0, np.array([1.0, 0, 0])
    else:
        x_h, e = door_x0 + door_w, np.array([-1.0, 0, 0])
    x_free = x_h + e[0] * door_w
    standoff = 0.045
    bar_c = np.array([x_free - e[0] * 0.055, td, handle_z])
    prims += _bar_handle(bar_c, handle_len, True, standoff, handle_mat)
    # The hand on the free-edge side pulls (a person facing -y has +x on their left).
    side = "right" if e[0] < 0 else "left"
    axis = np.cross(e, [0.0, 1.0, 0.0])
    pivot = np.array([x_h, 0.0, door_z0])
    hi = np.deg2rad(range_deg)
    return ProceduralObject(category, "revolute", axis, pivot, (0.0, float(hi)), prims, materials,
                            [_bar_grasp(side, bar_c, standoff, 0.014, [0.0, 1.0, 0.0])],
                            extent_x=(-W / 2, W / 2))


def _metal_or_paint(rng, name):
    if rng.random() < 0.5:
        return Material(name, tx.brushed_metal(rng), 0.4, roughness=0.5, metallic=0.3)
    color = rng.uniform([0.75, 0.75, 0.75], [0.97, 0.97, 0.97]) * rng.uniform([0.85, 0.9, 0.9],
                                                                                [1.0, 1.0, 1.0])
    return Material(name, tx.painted(rng, color), 0.5, roughness=0.6)


def make_cabinet(rng) -> ProceduralObject:
    W, D, H = rng.uniform(0.45, 0.65), rng.uniform(0.38, 0.5), rng.uniform(1.05, 1.45)
    plinth = rng.uniform(0.05, 0.1)
    mats = {
        "body": Material("body", tx.wood(rng), 0.6),
        "inner": Material("inner", tx.painted(rng, rng.uniform(0.6, 0.85, 3)), 0.5),
        "door": Material("door", tx.wood(rng), 0.6),
        "handle": Material("handle", tx.brushed_metal(rng), 0.2, 0.45, 0.5),
        "plinth": Material("plinth", tx.painted(rng, rng.uniform(0.1, 0.3, 3)), 0.4),
    }
    extra = [_box([W - 0.04, D - 0.04, plinth], [0, -D / 2, plinth / 2], "plinth")]
    hz = float(np.clip(rng.uniform(0.85, 1.05), plinth + 0.3, plinth + H - 0.15))
    return _hinged_door_object("cabinet", rng, W, D, H, plinth, H - 0.004, plinth + 0.002, mats,
                               "body", "inner", "door", "handle", int(rng.integers(1, 3)),
                               rng.uniform(65, 95), hz, rng.uniform(0.12, 0.25), extra=extra)


def make_fridge(rng) -> ProceduralObject:
    W, D, H = rng.uniform(0.55, 0.68), rng.uniform(0.6, 0.7), rng.uniform(1.6, 1.85)
    shell = _metal_or_paint(rng, "body")
    door = Material("door", tx.with_labels(rng, shell.texture, n=3), shell.tile_m,
                    shell.roughness, shell.metallic)
    mats = {
        "body": shell, "door": door,
        "inner": Material("inner", tx.painted(rng, rng.uniform(0.85, 0.97, 3), strength=0.12), 0.3),
        "handle": Material("handle", tx.brushed_metal(rng, tint=rng.uniform(0.2, 0.8, 3)), 0.2,
                           0.4, 0.5),
        "feet": Material("feet", tx.painted(rng, [0.1, 0.1, 0.1]), 0.3),
    }
    z0 = 0.04
    extra = [_box([W - 0.06, D - 0.06, z0], [0, -D / 2, z0 / 2], "feet")]
    for k in range(3):  # food boxes on the shelves, so the open fridge has texture inside
        z = z0 + H * (k + 1) / 4 + 0.018
        s = rng.uniform(0.08, 0.16, 3)
        extra.append(_box(s, [rng.uniform(-W / 4, W / 4), -D / 2, z + s[2] / 2],
                          "inner_goods"))
    mats["inner_goods"] = Material("inner_goods", tx.with_labels(
        rng, tx.painted(rng, rng.uniform(0.2, 0.9, 3)), n=2), 0.15)
    return _hinged_door_object("fridge", rng, W, D, H, z0, H - 0.004, z0 + 0.002, mats, "body",
                               "inner", "door", "handle", 3, rng.uniform(50, 80),
                               rng.uniform(0.95, 1.15), rng.uniform(0.35, 0.6), extra=extra)


def _table(rng, W, D, H, y_front) -> tuple[list[Primitive], dict[str, Material]]:
    top = 0.03
    mats = {"table": Material("table", tx.wood(rng), 0.7),
            "table_leg": Material("table_leg", tx.painted(rng, rng.uniform(0.1, 0.4, 3)), 0.3)}
    yc = y_front - D / 2
    prims = [_box([W, D, top], [0, yc, H - top / 2], "table")]
    for sx in (-1, 1):
        for sy in (-1, 1):
            prims.append(_box([0.05, 0.05, H - top],
                              [sx * (W / 2 - 0.05), yc + sy * (D / 2 - 0.05), (H - top) / 2],
                              "table_leg"))
    return prims, mats


def make_microwave(rng) -> ProceduralObject:
    W, D, H = rng.uniform(0.45, 0.58), rng.uniform(0.34, 0.42), rng.uniform(0.27, 0.34)
    th = rng.uniform(0.74, 0.92)
    shell = _metal_or_paint(rng, "body")
    mats = {
        "body": shell,
        "inner": Material("inner", tx.painted(rng, rng.uniform(0.55, 0.8, 3)), 0.25),
        "door": Material("door", tx.with_labels(rng, tx.glass(rng), n=1), 0.35, 0.3),
        "panel": Material("panel", tx.with_labels(rng, tx.painted(rng, rng.uniform(0.05, 0.3, 3)),
                                                  n=3, words=("START", "STOP", "700W", "1:30",
                                                              "DEFROST")), 0.12),
        "handle": Material("handle", tx.brushed_metal(rng), 0.15, 0.45, 0.5),
    }
    panel_w = W * rng.uniform(0.22, 0.28)
    door_w = W - panel_w - 0.006
    # The control panel sits on the right as seen from the front (world -x side).
    door_x0 = -W / 2 + panel_w + 0.004
    extra = [_box([panel_w, 0.02, H - 0.01], [-W / 2 + panel_w / 2, 0.01, th + H / 2], "panel")]
    obj = _hinged_door_object("microwave", rng, W, D, H, th, H - 0.012, th + 0.006, mats, "body",
                              "inner", "door", "handle", 0, rng.uniform(70, 95),
                              th + H / 2, H * 0.6, door_w=door_w, door_x0=door_x0, extra=extra,
                              hinge_at_min_x=False)
    table, tmats = _table(rng, rng.uniform(0.9, 1.3), rng.uniform(0.55, 0.7), th, 0.1)
    obj.support, obj.materials = table, {**obj.materials, **tmats}
    return obj


def make_washing_machine(rng) -> ProceduralObject:
    W, D, H = rng.uniform(0.58, 0.62), rng.uniform(0.52, 0.6), rng.uniform(0.82, 0.88)
    color = rng.uniform([0.85, 0.85, 0.85], [0.98, 0.98, 0.98])
    mats = {
        "body": Material("body", tx.with_labels(rng, tx.painted(rng, color), n=2,
                                                words=("ECO", "1400", "A+++", "40C")), 0.6),
        "inner": Material("inner", tx.brushed_metal(rng), 0.15, 0.4, 0.6),
        "door": Material("door", tx.glass(rng), 0.3, 0.3),
        "ring": Material("ring", tx.painted(rng, rng.uniform(0.5, 0.9, 3)), 0.2),
        "handle": Material("handle", tx.painted(rng, rng.uniform(0.1, 0.4, 3)), 0.1),
    }
    r = rng.uniform(0.15, 0.19)
    cz = rng.uniform(0.5, 0.56)
    tk = 0.02
    # A solid cabinet with a drum cavity: front plate with a hole approximated by the drum.
    prims = [
        _box([W, D - 0.02, H], [0, -D / 2 - 0.01, H / 2], "body"),
        _cyl(r * 0.95, 0.02, [0, 0.0, cz], "y", "inner"),
        _box([W - 0.04, 0.01, 0.12], [0, 0.005, H - 0.08], "ring"),
    ]
    hinge_left = bool(rng.random() < 0.5)
    sgn = 1.0 if hinge_left else -1.0
    x_h = -sgn * r * 1.05
    door_c = [0, tk / 2 + 0.02, cz]
    prims += [_cyl(r, tk, door_c, "y", "door", True, "door"),
              _cyl(r * 1.08, tk * 0.6, [0, 0.02 + tk * 0.3, cz], "y", "ring", True, "door_ring")]
    hx = sgn * (r * 1.08 - 0.03)
    handle_c = np.array([hx, 0.02 + tk, cz])
    prims += _bar_handle(handle_c, 0.1, True, 0.045, "handle")
    e = np.array([sgn, 0.0, 0.0])
    side = "right" if e[0] < 0 else "left"
    axis = np.cross(e, [0.0, 1.0, 0.0])
    pivot = np.array([x_h, 0.02, cz])
    return ProceduralObject("washing_machine", "revolute", axis, pivot,
                            (0.0, float(np.deg2rad(rng.uniform(70, 100)))), prims, mats,
                            [_bar_grasp(side, handle_c, 0.045, 0.014, [0.0, 1.0, 0.0])],
                            extent_x=(-W / 2, W / 2))


def make_drawer(rng) -> ProceduralObject:
    W, D, H = rng.uniform(0.5, 0.8), rng.uniform(0.42, 0.52), rng.uniform(1.0, 1.25)
    n = int(rng.integers(3, 6))
    mats = {
        "body": Material("body", tx.wood(rng), 0.6),
        "inner": Material("inner", tx.wood(rng), 0.4),
        "front": Material("front", tx.wood(rng) if rng.random() < 0.6 else tx.with_labels(
            rng, tx.painted(rng, rng.uniform(0.3, 0.9, 3)), n=3), 0.5),
        "handle": Material("handle", tx.brushed_metal(rng), 0.15, 0.45, 0.5),
    }
    tk = 0.018
    z0 = 0.06
    prims = _carcass(W, D, H - z0, z0, tk, "body", "inner")
    prims.append(_box([W - 0.04, D - 0.04, z0], [0, -D / 2, z0 / 2], "inner"))
    slot = (H - z0 - 2 * tk) / n
    top = n - 1  # the top drawer moves: its handle is at reaching height
    for k in range(n):
        zc = z0 + tk + slot * (k + 0.5)
        moving = k == top
        fh = slot - 0.006
        prims.append(_box([W - 0.006, 0.02, fh], [0, 0.01, zc], "front", moving,
                          "front" if moving else ""))
        if moving:
            dw, dd, dh = W - 2 * tk - 0.01, D - 0.05, fh * 0.7
            zb = zc - fh / 2 + 0.01
            prims += [
                _box([dw, dd, 0.01], [0, -dd / 2, zb], "inner", True),
                _box([0.012, dd, dh], [-dw / 2 + 0.006, -dd / 2, zb + dh / 2], "inner", True),
                _box([0.012, dd, dh], [dw / 2 - 0.006, -dd / 2, zb + dh / 2], "inner", True),
                _box([dw, 0.012, dh], [0, -dd + 0.006, zb + dh / 2], "inner", True),
            ]
            bar_c = np.array([0.0, 0.02, zc])
            prims += _bar_handle(bar_c, rng.uniform(0.12, 0.2), False, 0.045, "handle")
            grasp = _bar_grasp("right" if rng.random() < 0.7 else "left", bar_c, 0.045, 0.014,
                               [0.0, 1.0, 0.0], vertical=False)
        else:
            prims.append(_cyl(0.012, 0.025, [0, 0.0325, zc], "y", "handle"))
    travel = min(rng.uniform(0.15, 0.25), D - 0.1)
    return ProceduralObject("drawer", "prismatic", np.array([0.0, 1.0, 0.0]),
                            np.array([0.0, 0.0, z0 + tk + slot * (top + 0.5)]), (0.0, travel),
                            prims, mats, [grasp], extent_x=(-W / 2, W / 2))


def make_laptop(rng) -> ProceduralObject:
    th = rng.uniform(0.72, 0.78)
    bw, bd, bt = rng.uniform(0.3, 0.37), rng.uniform(0.21, 0.25), rng.uniform(0.016, 0.022)
    lt = rng.uniform(0.006, 0.009)
    shell = Material("shell", tx.brushed_metal(rng, tint=rng.uniform(0.3, 0.8, 3)), 0.3, 0.45, 0.5)
    mats = {"shell": shell,
            "keyboard": Material("keyboard", tx.keyboard(rng), max(bw, bd) * 1.05, 0.7),
            "screen": Material("screen", tx.screen(rng), max(bw, bd) * 1.05, 0.4),
            "lid": Material("lid", tx.with_labels(rng, shell.texture, n=1, words=("ARTHOI",)),
                            shell.tile_m, 0.45, 0.5)}
    y_front = -0.12  # laptop front edge, 12 cm behind the table edge at y = 0
    yc = y_front - bd / 2
    prims = [_box([bw, bd, bt], [0, yc, th + bt / 2], "shell"),
             _box([bw - 0.01, bd - 0.01, 0.001], [0, yc, th + bt + 0.0005], "keyboard")]
    # Lid lying on the base when closed (state 0); opening rotates it up about the back edge.
    lid_z = th + bt + 0.001 + lt / 2
    prims += [_box([bw, bd, lt], [0, yc, lid_z], "lid", True, "lid"),
              _box([bw - 0.016, bd - 0.016, 0.0008], [0, yc, lid_z - lt / 2 - 0.0004], "screen",
                   True, "screen")]
    grip = _box([0.06, 0.008, lt], [0, y_front + 0.002, lid_z], "lid", True, "handle")
    prims.append(grip)
    pivot = np.array([0.0, y_front - bd, th + bt + 0.001])
    axis = np.array([1.0, 0.0, 0.0])  # a positive angle about +x lifts the front edge (+y) up
    grasp = Grasp("right" if rng.random() < 0.7 else "left",
                  np.array([0.0, y_front + 0.006, lid_z]), np.array([0.0, 1.0, 0.0]),
                  np.array([1.0, 0.0, 0.0]))
    table, tmats = _table(rng, rng.uniform(0.9, 1.3), rng.uniform(0.55, 0.7), th, 0.0)
    obj = ProceduralObject("laptop", "revolute", axis, pivot,
                           (0.0, float(np.deg2rad(rng.uniform(95, 120)))), prims,
                           {**mats, **tmats}, [grasp], support=table, front_y=0.0,
                           extent_x=(-bw / 2, bw / 2))
    return obj


def make_box(rng, pull: bool = False) -> ProceduralObject:
    """A rigid box on the floor; pushed away (-y) with the palms on its top by the front edge,
    or pulled towards the person (+y) holding its side faces."""
    W, D, H = rng.uniform(0.4, 0.6), rng.uniform(0.4, 0.6), rng.uniform(0.9, 1.1)
    mats = {"box": Material("box", tx.cardboard(rng), max(W, D, H) * 1.05, 0.9)
            if rng.random() < 0.6 else Material("box", tx.wood(rng), 0.5)}
    prims = [_box([W, D, H], [0, -D / 2, H / 2], "box", True, "handle")]
    grasps = []
    for side, sx in (("left", 1.0), ("right", -1.0)):  # the person faces -y: +x is their left
        if pull:
            grasps.append(Grasp(side, np.array([sx * W / 2, -min(0.1, D / 4), H * 0.75]),
                                np.array([sx, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])))
        else:
            # Palms on the top just behind the front edge, fingers forward: how one pushes a
            # waist-high box (palms flat on its front face would need the arms below the hips).
            # The grasp point is the palm's centre, half a hand's thickness above the top.
            grasps.append(Grasp(side, np.array([sx * W * 0.3, -min(0.08, D / 5), H + 0.03]),
                                np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]),
                                wraps=False))
    travel = rng.uniform(0.12, 0.2)  # one push or pull without stepping
    axis = np.array([0.0, 1.0, 0.0]) if pull else np.array([0.0, -1.0, 0.0])
    return ProceduralObject("box", "free", axis, np.array([0.0, -D / 2, H / 2]),
                            (0.0, travel), prims, mats, grasps, extent_x=(-W / 2, W / 2))


BUILDERS = {
    "cabinet": make_cabinet,
    "drawer": make_drawer,
    "fridge": make_fridge,
    "microwave": make_microwave,
    "laptop": make_laptop,
    "washing_machine": make_washing_machine,
    "box": make_box,
}


def make_object(category: str, action: str, rng: np.random.Generator) -> ProceduralObject:
    if category == "box":
        return make_box(rng, pull=action == "pull")
    return BUILDERS[category](rng)
