"""The furnished layouts of the synthetic scenes: a room (``room``) and a three-room apartment
(``apartment``), built from boxes, cylinders and spheres that touch but never overlap.

World frame: z up, floor at z = 0, metres. Geometry is fixed; the seed picks the textures.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Sequence, Tuple

import numpy as np

from semslam.data.synthetic_primitives import NUM_FACES, Primitive, primitive_sdf
from semslam.data.synthetic_texture import make_texture

#: class id -> name (0 = unknown); shared by every synthetic scene
CLASS_NAMES: Tuple[str, ...] = (
    "unknown", "floor", "wall", "ceiling", "table", "chair", "cabinet", "sofa", "lamp", "shelf",
    "box", "ball", "plant", "bed", "picture",
)
CLASS_ID: Dict[str, int] = {n: i for i, n in enumerate(CLASS_NAMES)}

#: base colours per class (the textures are tones of these)
_BASE = {
    "floor": (0.55, 0.42, 0.30), "wall": (0.72, 0.70, 0.62), "ceiling": (0.80, 0.80, 0.78),
    "table": (0.50, 0.32, 0.20), "chair": (0.30, 0.38, 0.55), "cabinet": (0.62, 0.55, 0.42),
    "sofa": (0.55, 0.22, 0.22), "lamp": (0.85, 0.80, 0.45), "shelf": (0.45, 0.50, 0.35),
    "box": (0.70, 0.55, 0.30), "ball": (0.25, 0.55, 0.60), "plant": (0.25, 0.50, 0.25),
    "bed": (0.45, 0.45, 0.65), "picture": (0.60, 0.35, 0.55),
}


@dataclass
class Layout:
    """Primitives plus the instance table: ``instances[id] = (class id, name)``."""

    name: str
    primitives: List[Primitive] = field(default_factory=list)
    instances: Dict[int, Tuple[int, str]] = field(default_factory=dict)

    def sdf(self, points: np.ndarray) -> np.ndarray:
        out = np.full(len(points), np.inf)
        for p in self.primitives:
            np.minimum(out, primitive_sdf(p, points), out=out)
        return out


class _Builder:
    """Adds objects (groups of primitives sharing one instance id) with seeded textures."""

    def __init__(self, name: str, seed: int) -> None:
        self.layout = Layout(name)
        self.rng = np.random.default_rng(seed)
        self._next_instance = 1

    def instance(self, cls: str, name: str) -> int:
        iid = self._next_instance
        self._next_instance += 1
        self.layout.instances[iid] = (CLASS_ID[cls], name)
        return iid

    def _colour(self, cls: str) -> np.ndarray:
        return np.clip(np.asarray(_BASE[cls]) * self.rng.uniform(0.85, 1.15) + self.rng.normal(0, 0.04, 3), 0.05, 0.95)

    def add(self, kind: str, cls: str, iid: int, center, size, yaw: float = 0.0, name: str = "",
            cell_range=(0.08, 0.2)) -> None:
        n = NUM_FACES[kind]
        base = self._colour(cls)
        circ = None
        if kind == "cylinder":
            circ = 2 * np.pi * size[0]
        elif kind == "sphere":
            circ = 2 * np.pi * size[0]
        texs = tuple(
            make_texture(
                self.rng, base, cell_range, wrap_circumference=circ if (kind != "cylinder" or f == 0) else None
            )
            for f in range(n)
        )
        self.layout.primitives.append(Primitive(kind=kind, center=tuple(float(c) for c in center),
                                                size=tuple(float(s) for s in size), classes=(CLASS_ID[cls],) * n,
                                                instances=(iid,) * n, textures=texs, yaw=float(yaw), name=name))

    def shell(self, lo: Sequence[float], hi: Sequence[float]) -> None:
        """The room box seen from inside: faces -x, +x, -y, +y walls, -z floor, +z ceiling."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        floor, ceiling = self.instance("floor", "floor"), self.instance("ceiling", "ceiling")
        walls = [self.instance("wall", f"wall {s}") for s in ("-x", "+x", "-y", "+y")]
        classes = (CLASS_ID["wall"],) * 4 + (CLASS_ID["floor"], CLASS_ID["ceiling"])
        instances = tuple(walls) + (floor, ceiling)
        texs = tuple(make_texture(self.rng, self._colour(c), (0.1, 0.22)) for c in ("wall",) * 4 + ("floor", "ceiling"))
        self.layout.primitives.append(Primitive(kind="box", center=tuple((lo + hi) / 2), size=tuple((hi - lo) / 2),
                                                classes=classes, instances=instances, textures=texs, inverted=True,
                                                name="shell"))

    # --- furniture: (x, y) of the footprint centre, yaw about z; everything stands on z = 0 ----
    def _at(self, xy, yaw: float, local) -> Tuple[float, float]:
        c, s = np.cos(yaw), np.sin(yaw)
        return (xy[0] + c * local[0] - s * local[1], xy[1] + s * local[0] + c * local[1])

    def table(self, xy, length: float, width: float, height: float = 0.75, yaw: float = 0.0) -> None:
        iid = self.instance("table", "table")
        top = 0.03
        self.add("box", "table", iid, (*xy, height - top / 2), (length / 2, width / 2, top / 2), yaw, "table top")
        leg_h = height - top
        for sx in (-1, 1):
            for sy in (-1, 1):
                c = self._at(xy, yaw, (sx * (length / 2 - 0.07), sy * (width / 2 - 0.07)))
                self.add("box", "table", iid, (*c, leg_h / 2), (0.03, 0.03, leg_h / 2), yaw, "table leg")

    def chair(self, xy, yaw: float) -> None:
        """Seat, legs and a back on the seat's -y edge (local frame)."""
        iid = self.instance("chair", "chair")
        seat_h, t = 0.45, 0.04
        self.add("box", "chair", iid, (*xy, seat_h - t / 2), (0.22, 0.22, t / 2), yaw, "chair seat")
        for sx in (-1, 1):
            for sy in (-1, 1):
                c = self._at(xy, yaw, (sx * 0.18, sy * 0.18))
                self.add(
                    "box", "chair", iid, (*c, (seat_h - t) / 2), (0.025, 0.025, (seat_h - t) / 2), yaw, "chair leg"
                )
        c = self._at(xy, yaw, (0.0, -0.2))
        self.add("box", "chair", iid, (*c, seat_h + 0.22), (0.22, 0.02, 0.22), yaw, "chair back")

    def block(
        self, cls: str, xy, half: Tuple[float, float, float], yaw: float = 0.0, z0: float = 0.0, name: str = ""
    ) -> int:
        iid = self.instance(cls, name or cls)
        self.add("box", cls, iid, (*xy, z0 + half[2]), half, yaw, name or cls)
        return iid

    def sofa(self, xy, yaw: float, length: float = 2.0) -> None:
        """Base, a back on the local -y side, arms at both ends."""
        iid = self.instance("sofa", "sofa")
        L, D = length / 2, 0.45
        self.add("box", "sofa", iid, (*xy, 0.2), (L, D, 0.2), yaw, "sofa base")
        c = self._at(xy, yaw, (0.0, -D + 0.12))
        self.add("box", "sofa", iid, (*c, 0.65), (L - 0.15, 0.12, 0.25), yaw, "sofa back")
        for sx in (-1, 1):
            c = self._at(xy, yaw, (sx * (L - 0.075), 0.0))
            self.add("box", "sofa", iid, (*c, 0.52), (0.075, D, 0.12), yaw, "sofa arm")

    def lamp(self, xy, height: float = 1.5) -> None:
        iid = self.instance("lamp", "floor lamp")
        self.add("cylinder", "lamp", iid, (*xy, 0.02), (0.16, 0.02), name="lamp foot")
        pole = height - 0.04
        self.add("cylinder", "lamp", iid, (*xy, 0.04 + pole / 2), (0.02, pole / 2), name="lamp pole")
        self.add("sphere", "lamp", iid, (*xy, height + 0.18), (0.18,), name="lamp shade")

    def shelf(self, xy, yaw: float, width: float = 0.8, height: float = 1.8, depth: float = 0.36) -> None:
        """Two side panels and four boards between them."""
        iid = self.instance("shelf", "shelf")
        t = 0.02
        for sx in (-1, 1):
            c = self._at(xy, yaw, (sx * (width / 2 - t), 0.0))
            self.add("box", "shelf", iid, (*c, height / 2), (t, depth / 2, height / 2), yaw, "shelf side")
        inner = width / 2 - 2 * t
        for k in range(4):
            z = 0.05 + k * (height - 0.1) / 3
            self.add("box", "shelf", iid, (*xy, z), (inner, depth / 2, 0.015), yaw, "shelf board")

    def plant(self, xy) -> None:
        iid = self.instance("plant", "plant")
        self.add("cylinder", "plant", iid, (*xy, 0.17), (0.15, 0.17), name="plant pot")
        self.add("sphere", "plant", iid, (*xy, 0.34 + 0.26), (0.26,), name="plant leaves")

    def ball(self, xy, r: float = 0.15) -> None:
        iid = self.instance("ball", "ball")
        self.add("sphere", "ball", iid, (*xy, r), (r,), name="ball")

    def bed(self, xy, yaw: float, length: float = 2.0, width: float = 0.9) -> None:
        """Mattress block and a headboard at the local -x end."""
        iid = self.instance("bed", "bed")
        self.add("box", "bed", iid, (*xy, 0.25), (length / 2 - 0.04, width / 2, 0.25), yaw, "bed base")
        c = self._at(xy, yaw, (-length / 2 + 0.02, 0.0))
        self.add("box", "bed", iid, (*c, 0.5), (0.02, width / 2, 0.5), yaw, "headboard")

    def picture(self, center, half_wh: Tuple[float, float], wall_axis: int, wall_sign: int) -> None:
        """A thin frame on a wall: ``wall_axis`` 0 (x = const wall) or 1, ``wall_sign`` the side
        of the room (+1: the wall at the max coordinate; the picture stands in front of it)."""
        iid = self.instance("picture", "picture")
        t = 0.015
        c = list(center)
        c[wall_axis] -= wall_sign * t
        half = [half_wh[0], half_wh[0], half_wh[1]]
        half[wall_axis] = t
        self.add("box", "picture", iid, c, half, name="picture", cell_range=(0.05, 0.12))


def room_layout(seed: int = 0) -> Layout:
    """A 6.4 x 5.2 x 3 m furnished room, centred on the origin (x in [-3.2, 3.2], y in [-2.6, 2.6])."""
    b = _Builder("room", seed)
    X, Y, Z = 3.2, 2.6, 3.0
    b.shell((-X, -Y, 0.0), (X, Y, Z))
    b.table((-2.1, 1.75), 1.2, 0.7)
    b.chair((-2.1, 1.15), 0.0)  # back on the -y side: it faces the table
    b.chair((-1.1, 1.85), np.pi / 2 + 0.3)
    b.block("cabinet", (X - 0.26, -0.3), (0.25, 0.5, 0.45), name="cabinet")
    b.block("box", (X - 0.26, -0.3), (0.16, 0.16, 0.12), yaw=0.5, z0=0.9, name="box on cabinet")
    b.sofa((0.3, -Y + 0.46), 0.0, length=2.0)
    b.lamp((-1.05, -Y + 0.35))
    b.shelf((-X + 0.19, -1.1), np.pi / 2, width=0.9)
    b.block("box", (2.3, 2.15), (0.2, 0.2, 0.2), yaw=0.35, name="box")
    b.block("box", (2.3, 2.15), (0.13, 0.13, 0.1), yaw=-0.2, z0=0.4, name="small box")
    b.ball((1.55, -1.75))
    b.plant((2.7, -2.1))
    b.picture((0.8, Y, 1.7), (0.45, 0.3), 1, +1)
    b.picture((X, 1.4, 1.6), (0.35, 0.4), 0, +1)
    b.picture((-X, 0.9, 1.7), (0.4, 0.3), 0, -1)
    return b.layout


#: apartment partition walls at x = +-PARTITION_X, doorways centred at y = +-DOOR_Y
APARTMENT_HALF = (7.5, 2.5, 2.8)
PARTITION_X = 2.5
DOOR_Y = 1.0
DOOR_HALF_WIDTH = 0.6
DOOR_HEIGHT = 2.15
WALL_HALF_THICKNESS = 0.075


def apartment_layout(seed: int = 0) -> Layout:
    """Three rooms in a row (15 x 5 x 2.8 m), joined by two doorways in each partition wall."""
    b = _Builder("apartment", seed)
    X, Y, Z = APARTMENT_HALF
    b.shell((-X, -Y, 0.0), (X, Y, Z))
    t = WALL_HALF_THICKNESS
    for k, xw in enumerate((-PARTITION_X, PARTITION_X)):
        iid = b.instance("wall", f"partition {k}")
        y_edges = [
            -Y,
            -DOOR_Y - DOOR_HALF_WIDTH,
            -DOOR_Y + DOOR_HALF_WIDTH,
            DOOR_Y - DOOR_HALF_WIDTH,
            DOOR_Y + DOOR_HALF_WIDTH,
            Y,
        ]
        for s in range(5):
            y0, y1 = y_edges[s], y_edges[s + 1]
            if s % 2 == 0:  # a full-height wall piece
                b.add("box", "wall", iid, (xw, (y0 + y1) / 2, Z / 2), (t, (y1 - y0) / 2, Z / 2), name="partition")
            else:  # the lintel over a doorway
                hz = (Z - DOOR_HEIGHT) / 2
                b.add("box", "wall", iid, (xw, (y0 + y1) / 2, DOOR_HEIGHT + hz), (t, (y1 - y0) / 2, hz), name="lintel")
    # west room: bedroom
    b.bed((-5.0, Y - 0.46), 0.0, length=2.0, width=0.9)
    b.block("cabinet", (-4.6, -Y + 0.26), (0.45, 0.25, 0.4), name="wardrobe")
    b.shelf((-X + 0.2, 0.0), np.pi / 2, width=1.0, height=1.6)
    b.lamp((-3.0, -Y + 0.35))
    b.block("box", (-3.6, 0.0), (0.25, 0.25, 0.2), yaw=0.4, name="box")
    b.picture((-5.0, -Y, 1.6), (0.4, 0.3), 1, -1)
    # middle room: living room
    b.sofa((0.0, Y - 0.46), np.pi, length=2.2)
    b.table((0.0, 0.0), 1.3, 0.7, height=0.45)
    b.plant((1.9, -Y + 0.45))
    b.lamp((-1.9, -Y + 0.35))
    b.ball((1.0, -Y + 0.5), r=0.2)
    b.picture((0.0, -Y, 1.6), (0.5, 0.35), 1, -1)
    # east room: study
    b.table((4.4, -Y + 0.42), 1.4, 0.75)
    b.chair((4.4, -Y + 0.85), np.pi)
    b.shelf((X - 0.2, 0.0), -np.pi / 2, width=1.2)
    b.block("cabinet", (4.2, Y - 0.26), (0.5, 0.25, 0.5), name="cabinet")
    b.block("box", (3.6, 0.0), (0.2, 0.3, 0.25), yaw=0.2, name="box")
    b.picture((5.0, Y, 1.7), (0.45, 0.3), 1, +1)
    return b.layout


LAYOUTS = {"room": room_layout, "apartment": apartment_layout}
