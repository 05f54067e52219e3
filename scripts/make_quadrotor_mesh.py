"""Write the quadrotor's visual mesh, ``assets/quadrotor.obj``, with trimesh.

A Crazyflie-sized airframe in the body frame (x forward, z up, metres): a flat centre board
with a battery pack, two crossed arms on the diagonals, a motor can at each rotor position
(+-0.0325, +-0.0325) and a thin propeller disc above it.  The geometry is fixed and the export
is deterministic, so running the script again rewrites the identical file.

    python scripts/make_quadrotor_mesh.py [OUT]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import trimesh

ROTOR_XY = 0.0325  # m, rotor position on each axis (0.046 m from the centre)
MOTOR_RADIUS, MOTOR_HEIGHT = 0.0035, 0.012  # m
PROP_RADIUS, PROP_THICKNESS = 0.022, 0.001  # m
SECTIONS = 24  # facets around each cylinder

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "assets" / "quadrotor.obj"


def airframe() -> trimesh.Trimesh:
    """The airframe as one mesh (a union of overlapping parts, not a watertight solid)."""
    parts = [
        trimesh.creation.box(extents=(0.036, 0.030, 0.004)),  # centre board
        trimesh.creation.box(extents=(0.026, 0.016, 0.008), transform=_translate(0, 0, -0.006)),  # battery
    ]
    arm_length = 2 * np.hypot(ROTOR_XY, ROTOR_XY)
    for angle in (np.pi / 4, -np.pi / 4):
        arm = trimesh.creation.box(extents=(arm_length, 0.005, 0.003))
        arm.apply_transform(trimesh.transformations.rotation_matrix(angle, (0, 0, 1)))
        parts.append(arm)
    for sx in (1, -1):
        for sy in (1, -1):
            x, y = sx * ROTOR_XY, sy * ROTOR_XY
            parts.append(trimesh.creation.cylinder(MOTOR_RADIUS, MOTOR_HEIGHT, sections=SECTIONS,
                                                   transform=_translate(x, y, 0.002)))
            parts.append(trimesh.creation.cylinder(PROP_RADIUS, PROP_THICKNESS, sections=2 * SECTIONS,
                                                   transform=_translate(x, y, 0.0085)))
    return trimesh.util.concatenate(parts)


def _translate(x: float, y: float, z: float) -> np.ndarray:
    return trimesh.transformations.translation_matrix((x, y, z))


def main(argv: list[str]) -> int:
    out = Path(argv[0]) if argv else DEFAULT_OUT
    text = trimesh.exchange.obj.export_obj(airframe(), include_normals=False, include_color=False,
                                           include_texture=False, digits=6)
    out.write_text(text)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
