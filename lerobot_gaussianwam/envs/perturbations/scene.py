"""light and background: the scene's lights and the materials of floor, walls and table."""

from __future__ import annotations

import math

import numpy as np

from .protocol import LiberoPerturbation


class LightPerturbation(LiberoPerturbation):
    """Scales each light's intensity (up to 15% x level, brighter or darker), tilts its
    direction (up to 10 deg x level), tints its colour, and from level 3 casts shadows."""

    name = "light"

    def apply(self, sim) -> None:
        model, rng, s = sim.model, self.rng, self.level
        gain = 1.0 + rng.choice([-1.0, 1.0]) * 0.15 * s * rng.uniform(0.5, 1.0)
        for light in range(model.nlight):
            tint = 1.0 + 0.06 * s * rng.uniform(-1.0, 1.0, size=3)
            self.set_model("light_diffuse", light, np.clip(model.light_diffuse[light] * gain * tint, 0.0, 1.0))
            self.set_model("light_specular", light, np.clip(model.light_specular[light] * gain, 0.0, 1.0))
            direction = model.light_dir[light].copy()
            axis = rng.normal(size=3)
            axis -= axis.dot(direction) * direction
            axis /= np.linalg.norm(axis) + 1e-12
            angle = math.radians(10.0 * s) * rng.uniform(0.5, 1.0)
            tilted = direction * math.cos(angle) + np.cross(axis, direction) * math.sin(angle)
            self.set_model("light_dir", light, tilted / np.linalg.norm(tilted))
            if s >= 3:
                self.set_model("light_castshadow", light, 1)


BACKGROUND_MATERIALS = ("floor", "wall", "table", "living_room", "kitchen", "study")


class BackgroundPerturbation(LiberoPerturbation):
    """Recolours the floor, wall and table materials towards a random colour (18% x level
    of the way), and from level 3 drops their textures so the colour is plain."""

    name = "background"

    def apply(self, sim) -> None:
        model, rng, s = sim.model, self.rng, self.level
        colours = {}
        for mat in range(model.nmat):
            name = model.material(mat).name
            if name.startswith("robot") or not any(key in name for key in BACKGROUND_MATERIALS):
                continue
            colour = np.append(rng.uniform(0.1, 0.9, size=3), 1.0)
            colours[mat] = (1 - 0.18 * s) * model.mat_rgba[mat] + 0.18 * s * colour
            self.set_model("mat_rgba", mat, colours[mat])
        if s >= 3:
            # The renderer copies material textures when its context is made, so a texture is
            # dropped by detaching the material from the geom (which then draws its own rgba).
            for geom in range(model.ngeom):
                if int(model.geom_matid[geom]) in colours:
                    self.set_model("geom_rgba", geom, colours[int(model.geom_matid[geom])])
                    self.set_model("geom_matid", geom, -1)
