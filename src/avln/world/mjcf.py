"""Turn a house layout into an MJCF string plus in-memory PNG texture assets.

Walls are boxes whose local xy-plane is the wall face (local z is the wall normal): MuJoCo projects 2D
textures onto a box along its local z, so an upright box would smear the texture into stripes. Geom names
encode what they belong to (``r<room>_...`` structure, ``o<obj>_...`` furniture) so segmentation can be mapped
back to rooms and objects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .furniture import parts
from .house import WALL_HEIGHT, House, wall_boxes
from .textures import TEXTURE_METRES, generate, png_bytes

CEILING_RGB = (0.92, 0.91, 0.88)


@dataclass
class SceneSource:
    xml: str
    assets: dict[str, bytes]


def _f(*vals: float) -> str:
    return " ".join(f"{v:.4f}" for v in vals)


def house_mjcf(house: House, texture_px: int = 64, offscreen: tuple[int, int] = (640, 480),
               antialias: bool = False) -> SceneSource:
    """MJCF + assets of ``house``; antialiasing (offsamples) and shadows are off by default: faster, and
    pixels stay single-surface so segmentation and RGB agree."""
    assets: dict[str, bytes] = {}
    tex_xml, mat_xml, geoms = [], [], []
    for room in house.rooms:
        for role, spec in (("floor", room.floor), ("wall", room.wall)):
            name = f"r{room.id}_{role}"
            assets[f"{name}.png"] = png_bytes(generate(spec, texture_px))
            rep = 1.0 / TEXTURE_METRES[spec.kind]
            tex_xml.append(f'<texture name="{name}" type="2d" file="{name}.png"/>')
            mat_xml.append(f'<material name="{name}" texture="{name}" texrepeat="{rep:.3f} {rep:.3f}" '
                           f'texuniform="true" specular="0.05" shininess="0.1"/>')
        cx, cy = room.centre
        hx, hy = (room.x1 - room.x0) / 2, (room.y1 - room.y0) / 2
        geoms.append(f'<geom name="r{room.id}_floor" type="box" size="{_f(hx, hy, 0.05)}" pos="{_f(cx, cy, -0.05)}" '
                     f'material="r{room.id}_floor"/>')
        geoms.append(f'<geom name="r{room.id}_ceiling" type="box" size="{_f(hx, hy, 0.05)}" '
                     f'pos="{_f(cx, cy, WALL_HEIGHT + 0.05)}" rgba="{_f(*CEILING_RGB, 1)}"/>')
    for k, (rid, axis, x0, y0, x1, y1, z0, z1) in enumerate(wall_boxes(house)):
        cx, cy, cz = (x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2
        hz = (z1 - z0) / 2
        if axis == "x":
            size, axes = (abs(x1 - x0) / 2, hz, abs(y1 - y0) / 2), "1 0 0 0 0 1"
        else:
            size, axes = (abs(y1 - y0) / 2, hz, abs(x1 - x0) / 2), "0 1 0 0 0 1"
        geoms.append(f'<geom name="r{rid}_wall{k}" type="box" size="{_f(*size)}" pos="{_f(cx, cy, cz)}" '
                     f'xyaxes="{axes}" material="r{rid}_wall"/>')
    for obj in house.objects:
        yaw = math.radians(obj.yaw)
        c, s = math.cos(yaw), math.sin(yaw)
        for j, (gtype, size, (lx, ly, lz), rgb) in enumerate(parts(obj.category, obj.w, obj.d, obj.h, obj.colour, obj.accent)):
            # local +y -> heading yaw (clockwise from +y); local +x -> 90 degrees further clockwise
            wx = obj.x + lx * c + ly * s
            wy = obj.y - lx * s + ly * c
            wz = obj.z + lz
            if gtype == "box":
                extra = f'size="{_f(*size)}" xyaxes="{_f(c, -s, 0, s, c, 0)}"'
            elif gtype == "cylinder":
                extra = f'size="{_f(size[0], size[1])}"'
            else:
                extra = f'size="{_f(size[0])}"'
            geoms.append(f'<geom name="o{obj.id}_p{j}" type="{gtype}" {extra} pos="{_f(wx, wy, wz)}" '
                         f'rgba="{_f(*rgb, 1)}" group="1"/>')
    bx0, by0, bx1, by1 = house.bounds
    xml = f"""<mujoco model="{house.scan}">
  <compiler angle="radian"/>
  <visual>
    <global offwidth="{offscreen[0]}" offheight="{offscreen[1]}"/>
    <quality offsamples="{4 if antialias else 0}" shadowsize="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.35 0.35 0.35" specular="0 0 0"/>
    <map znear="0.02" zfar="50"/>
    <rgba haze="0 0 0 1"/>
  </visual>
  <default><geom contype="0" conaffinity="0"/></default>
  <asset>
    {chr(10).join('    ' + t for t in tex_xml)}
    {chr(10).join('    ' + m for m in mat_xml)}
  </asset>
  <worldbody>
    <light directional="true" castshadow="false" dir="0.3 0.5 -1" diffuse="0.35 0.35 0.33" specular="0 0 0"/>
    <light directional="true" castshadow="false" dir="-0.4 -0.2 -1" diffuse="0.2 0.2 0.22" specular="0 0 0"/>
    {chr(10).join('    ' + g for g in geoms)}
  </worldbody>
</mujoco>
"""
    return SceneSource(xml, assets)
