"""Pieces shared by the kitchen's MJCF builders (`envs.kitchen_mjcf`, `envs.appliances`): the counter's frame
constants, the palette slots, a geom-XML builder that records each geom's palette slot, and the counter run.

World frame: x points from the robot to the back wall, z up (m).
"""
from __future__ import annotations

import numpy as np

from envs import collision

COUNTER_X = 0.40          # counter front edge (m)
WALL_X = 1.00             # back wall face (m)
COUNTER_Z = 0.90          # counter top surface (m)

# Palette slots: geoms sharing a slot share a random colour per episode.
PALETTE = ("floor", "wall", "counter", "cabinet", "handle", "steel", "dark", "appliance",
           "object", "mug", "accent")


class Builder:
    """Collects geom XML with names so that palette slots map to geom ids after compiling."""

    def __init__(self):
        self.palette: dict[str, str] = {}
        self.n = 0

    def geom(self, kind: str, size, pos, palette: str, cls: str, extra: str = "") -> str:
        name = f"k{self.n}"
        self.n += 1
        self.palette[name] = palette
        s = " ".join(f"{v:.4f}" for v in size)
        p = " ".join(f"{v:.4f}" for v in pos)
        return f'<geom name="{name}" type="{kind}" size="{s}" pos="{p}" {cls} {extra}/>'

    def box(self, lo, hi, palette, cls=collision.VISUAL, extra=""):
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        return self.geom("box", (hi - lo) / 2, (hi + lo) / 2, palette, cls, extra)


def look_at(pos, target) -> str:
    """MJCF `xyaxes` for a camera at `pos` looking at `target` (world z up)."""
    f = np.asarray(target, float) - np.asarray(pos, float)
    f /= np.linalg.norm(f)
    x = np.cross(f, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(x, f)
    return " ".join(f"{v:.4f}" for v in (*x, *y))


def counter_run(b: Builder, y0: float, y1: float, top=collision.VISUAL, front=True) -> list:
    """A run of counter from y0 to y1 (m): top (collision class `top`), cabinet front and toe kick (unless `front`
    is False: an appliance stands under it), backsplash."""
    g = [b.box((COUNTER_X, y0, COUNTER_Z - 0.04), (WALL_X, y1, COUNTER_Z), "counter", top)]
    if front:
        g += [b.box((COUNTER_X + 0.05, y0, 0.1), (WALL_X, y1, COUNTER_Z - 0.04), "cabinet"),
              b.box((COUNTER_X + 0.09, y0, 0), (WALL_X, y1, 0.1), "dark")]
    return g + [b.box((WALL_X - 0.01, y0, COUNTER_Z), (WALL_X, y1, COUNTER_Z + 0.5), "accent")]
