"""The play table's generated assets: the colours of its parts, the low-polygon Panda URDF and the desk URDF
(drawer, sliding door, button, switch, LED, lightbulb) built from the numbers in ``limt_lerobot.tasks.scene``.

Generated URDFs are cached in ``$LIMT_CACHE_DIR/playtable`` or a per-user temp folder, never in the tree.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

import numpy as np
import pybullet_data

from limt_lerobot.io import atomic_write_text
from limt_lerobot.tasks import scene as S

COLORS = {
    "floor": (0.33, 0.33, 0.36, 1.0),
    "desk": (0.62, 0.45, 0.28, 1.0),
    "desk_dark": (0.48, 0.34, 0.21, 1.0),
    "cabinet": (0.74, 0.62, 0.46, 1.0),
    "door": (0.36, 0.46, 0.60, 1.0),
    "drawer": (0.55, 0.38, 0.22, 1.0),
    "handle": (0.12, 0.12, 0.12, 1.0),
    "button_base": (0.25, 0.25, 0.25, 1.0),
    "button": (0.08, 0.08, 0.08, 1.0),
    "led_off": (0.88, 0.88, 0.88, 1.0),
    "led_on": (0.0, 1.0, 0.0, 1.0),
    "bulb_off": (0.90, 0.90, 0.90, 1.0),
    "bulb_on": (1.0, 1.0, 0.0, 1.0),
    "stand": (0.22, 0.22, 0.24, 1.0),
    "arm": (0.92, 0.92, 0.92, 1.0),
    "hand": (0.30, 0.30, 0.32, 1.0),
    "red": (1.0, 0.0, 0.0, 1.0),
    "blue": (0.0, 0.0, 1.0, 1.0),
    "pink": (1.0, 0.0, 1.0, 1.0),
}


def _cache_dir() -> Path:
    root = os.environ.get("LIMT_CACHE_DIR")
    path = Path(root) / "playtable" if root else Path(tempfile.gettempdir()) / f"limt_lerobot_{os.getuid()}"
    path.mkdir(parents=True, exist_ok=True)
    return path


def _write_cached(name: str, text: str) -> str:
    """Write ``text`` to a content-addressed file in the cache (atomic, safe across processes)."""
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    path = _cache_dir() / f"{name}_{digest}.urdf"
    if not path.exists():
        atomic_write_text(path, text)
    return str(path)


def lowpoly_panda_urdf() -> str:
    """Path of the pybullet_data Panda URDF with its visual meshes replaced by the collision meshes."""
    src = Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"
    collision_dir = (src.parent / "meshes" / "collision").as_posix() + "/"
    text = src.read_text()
    text = text.replace("package://meshes/visual/", collision_dir).replace(
        "package://meshes/collision/", collision_dir
    )
    return _write_cached("panda_lowpoly", text)


def desk_urdf() -> str:
    """Path of the desk URDF (``desk_urdf_text``) in the cache."""
    return _write_cached("playtable_desk", desk_urdf_text())


# ---------------------------------------------------------------- desk URDF
def _box(lo, hi, color: str, collide: bool = True) -> str:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    c, size = (lo + hi) / 2, hi - lo
    geom = f'<geometry><box size="{size[0]:.4f} {size[1]:.4f} {size[2]:.4f}"/></geometry>'
    origin = f'<origin xyz="{c[0]:.4f} {c[1]:.4f} {c[2]:.4f}"/>'
    rgba = " ".join(f"{v:.3f}" for v in COLORS[color])
    out = f'<visual>{origin}{geom}<material name="{color}"><color rgba="{rgba}"/></material></visual>'
    if collide:
        out += f"<collision>{origin}{geom}</collision>"
    return out


def _sphere(center, radius: float, color: str) -> str:
    c = center
    rgba = " ".join(f"{v:.3f}" for v in COLORS[color])
    return (
        f'<visual><origin xyz="{c[0]:.4f} {c[1]:.4f} {c[2]:.4f}"/><geometry><sphere radius="{radius}"/>'
        f'</geometry><material name="{color}"><color rgba="{rgba}"/></material></visual>'
    )


def _inertial(mass: float, center) -> str:
    c = center
    return (
        f'<inertial><origin xyz="{c[0]:.4f} {c[1]:.4f} {c[2]:.4f}"/><mass value="{mass}"/>'
        '<inertia ixx="0.002" ixy="0" ixz="0" iyy="0.002" iyz="0" izz="0.002"/></inertial>'
    )


def desk_urdf_text() -> str:
    """The desk as one fixed-base multibody: drawer, sliding door, button and switch on prismatic joints
    (ranges from ``scene.JOINT_RANGES``) and LED / lightbulb links whose colour shows their state.
    Geometry is in world coordinates at joint value 0 (every joint origin is the world origin)."""
    top, front = S.DESK_TOP_Z, S.DESK_FRONT_Y
    cab_y, shelf = S.CABINET_FRONT_Y, S.SHELF_TOP_Z
    cab_z = shelf - 0.02  # underside of the shelf
    # drawer: handle bar in front of the drawer face; the TCP hooks into the gap between them
    hx, hy, hz = S.DRAWER_HANDLE[0]
    face_y = front - 0.01  # closed drawer face (front side), 1 cm proud of the desk top
    bar_back = hy - 0.02  # bar's rear face, 2 cm in front of the TCP
    # sliding door and its handle
    sx, sy, sz = S.SLIDER_HANDLE[0]
    door_x = (sx - 0.145, sx + 0.145)
    door_y = (cab_y - 0.015, cab_y)
    # button and switch
    bx, by, bz = S.BUTTON_TOP[0]
    btn_top = bz - 0.007
    wx, wy, wz = S.SWITCH_HANDLE[0]
    tower_x = (wx - 0.05, wx + 0.08)
    lx, ly, lz = S.LED_POS
    ux, uy, uz = S.LIGHTBULB_POS

    base = "".join(
        [
            _box((-0.45, front, top - 0.03), (0.45, 0.22, top), "desk"),  # desk top
            _box((-0.45, front + 0.01, 0.0), (-0.41, front + 0.05, top - 0.03), "desk_dark"),  # legs
            _box((-0.45, 0.18, 0.0), (-0.41, 0.22, top - 0.03), "desk_dark"),
            _box((0.41, front + 0.01, 0.0), (0.45, front + 0.05, top - 0.03), "desk_dark"),
            _box((0.41, 0.18, 0.0), (0.45, 0.22, top - 0.03), "desk_dark"),
            _box(
                (hx - 0.16, front, top - 0.20), (hx + 0.16, 0.20, top - 0.03), "desk_dark"
            ),  # drawer carcass
            _box((-0.42, cab_y, top), (-0.40, 0.19, cab_z), "cabinet"),  # cabinet left wall
            _box((-0.42, 0.17, top), (tower_x[1], 0.19, cab_z), "cabinet"),  # back wall
            _box((door_x[1], cab_y, top), (tower_x[1], 0.19, cab_z), "cabinet"),  # switch tower
            _box((-0.42, cab_y, cab_z), (tower_x[1], 0.19, shelf), "cabinet"),  # shelf
            _box(
                (-0.42, cab_y - 0.02, top), (door_x[1], cab_y - 0.015, top + 0.008), "handle", collide=False
            ),  # rail
            _box((bx - 0.035, by - 0.035, top), (bx + 0.035, by + 0.035, btn_top - 0.02), "button_base"),
            _box(
                (wx - 0.015, cab_y - 0.006, wz - 0.03),
                (wx + 0.015, cab_y, wz + 0.115),
                "handle",
                collide=False,
            ),
            _box((ux - 0.02, uy - 0.02, shelf), (ux + 0.02, uy + 0.02, uz - 0.025), "stand", collide=False),
            _box(
                (-0.42, -0.54, 0.0), (-0.26, -0.38, S.ROBOT_BASE_POS[2]), "stand", collide=False
            ),  # robot stand
        ]
    )
    drawer = "".join(
        [
            _box((hx - 0.14, face_y - 0.015, 0.25), (hx + 0.14, face_y, hz + 0.03), "drawer"),  # front
            _box(
                (hx - 0.06, bar_back - 0.015, hz - 0.005), (hx + 0.06, bar_back, hz + 0.02), "handle"
            ),  # bar
            _box(
                (hx - 0.06, bar_back, hz - 0.005), (hx - 0.045, face_y - 0.015, hz + 0.02), "handle"
            ),  # standoffs
            _box((hx + 0.045, bar_back, hz - 0.005), (hx + 0.06, face_y - 0.015, hz + 0.02), "handle"),
            _box(
                (hx - 0.13, face_y, 0.25), (hx + 0.13, face_y + 0.23, 0.26), "drawer", collide=False
            ),  # body
            _box((hx - 0.14, face_y, 0.25), (hx - 0.13, face_y + 0.23, hz + 0.025), "drawer", collide=False),
            _box((hx + 0.13, face_y, 0.25), (hx + 0.14, face_y + 0.23, hz + 0.025), "drawer", collide=False),
            _box(
                (hx - 0.13, face_y + 0.22, 0.25),
                (hx + 0.13, face_y + 0.23, hz + 0.025),
                "drawer",
                collide=False,
            ),
        ]
    )
    door = "".join(
        [
            _box((door_x[0], door_y[0], top + 0.01), (door_x[1], door_y[1], cab_z - 0.01), "door"),
            _box((sx - 0.01, sy - 0.025, sz - 0.03), (sx + 0.01, door_y[0], sz + 0.025), "handle"),
        ]
    )
    button = _box((bx - 0.025, by - 0.025, btn_top - 0.02), (bx + 0.025, by + 0.025, btn_top), "button")
    switch = "".join(
        [
            _box((wx - 0.0125, wy - 0.02, wz - 0.01), (wx + 0.0125, cab_y, wz + 0.01), "handle"),
        ]
    )
    led = _box(
        (lx - 0.03, ly - 0.03, lz - 0.015), (lx + 0.03, ly + 0.03, lz + 0.015), "led_off", collide=False
    )
    bulb = _sphere((ux, uy, uz), 0.03, "bulb_off")

    def link(name, body, mass, center):
        return f'<link name="{name}">{_inertial(mass, center)}{body}</link>'

    def joint(name, child, kind, axis, limit):
        lim = f'<limit lower="{limit[0]}" upper="{limit[1]}" effort="1000" velocity="2"/>' if limit else ""
        return (
            f'<joint name="{name}" type="{kind}"><parent link="base"/><child link="{child}"/>'
            f'<origin xyz="0 0 0"/><axis xyz="{axis}"/>{lim}<dynamics damping="1.0"/></joint>'
        )

    R = S.JOINT_RANGES
    return "".join(
        [
            '<?xml version="1.0"?><robot name="playtable">',
            link("base", base, 0.0, (0, 0, 0)),
            link("drawer", drawer, 1.0, (hx, face_y + 0.1, 0.3)),
            link("slide", door, 0.5, (sx, cab_y, sz)),
            link("button", button, 0.05, (bx, by, btn_top - 0.01)),
            link("switch", switch, 0.05, (wx, wy, wz)),
            link("led", led, 0.0, (lx, ly, lz)),
            link("lightbulb", bulb, 0.0, (ux, uy, uz)),
            joint("base__drawer", "drawer", "prismatic", "0 -1 0", R["drawer"]),
            joint("base__slide", "slide", "prismatic", "-1 0 0", R["slider"]),
            joint("base__button", "button", "prismatic", "0 0 -1", R["button"]),
            joint("base__switch", "switch", "prismatic", "0 0 1", R["switch"]),
            joint("base__led", "led", "fixed", "0 0 1", None),
            joint("base__lightbulb", "lightbulb", "fixed", "0 0 1", None),
            "</robot>",
        ]
    )
