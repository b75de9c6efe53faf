"""Which teachers the pass runs (``--teacher.geometry``, ``--teacher.semantic``) and their settings.

Each teacher is a class of ``teachers/`` implementing ``interface.Teacher``; the two
tables below name them. Adding one is a class, a row here and, if it takes settings,
a field of ``TeacherArgs``: the pass does not change.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..config_errors import reported_config_errors
from ..gaussian_field.config import FitConfig
from .clip import CLIP_MODEL_ID, ClipSemanticTeacher
from .depth_anything import DA3_MODEL_ID, PROCESS_RES, DepthAnything3GeometryTeacher
from .interface import Teacher
from .sim import SimGeometryTeacher, SimSemanticTeacher
from .vggt import VGGT_MODEL_ID, VGGTGeometryTeacher

GEOMETRY_TEACHERS: dict[str, type] = {
    "sim": SimGeometryTeacher,
    "vggt": VGGTGeometryTeacher,
    "depth_anything_3": DepthAnything3GeometryTeacher,
}
SEMANTIC_TEACHERS: dict[str, type] = {"sim": SimSemanticTeacher, "clip": ClipSemanticTeacher}


@dataclass
class TeacherArgs:
    geometry: str = "sim"
    semantic: str = "sim"
    vggt_model: str = VGGT_MODEL_ID  # a Hub id or a local directory (geometry=vggt)
    da3_model: str = DA3_MODEL_ID  # a Hub id or a local directory (geometry=depth_anything_3)
    da3_process_res: int = PROCESS_RES  # the longer side of the images it sees (geometry=depth_anything_3)
    clip_model: str = CLIP_MODEL_ID  # a Hub id or a local directory (semantic=clip)
    projection_seed: int = 0  # seeds the orthogonal CLIP-to-64-D map

    def __post_init__(self) -> None:
        with reported_config_errors():
            self.check_names()

    def check_names(self) -> None:
        for role, name, table in (
            ("geometry", self.geometry, GEOMETRY_TEACHERS),
            ("semantic", self.semantic, SEMANTIC_TEACHERS),
        ):
            if name not in table:
                raise ValueError(f"{role} teacher {name!r} is not available; choose one of {list(table)}")

    def check(self, fit: FitConfig) -> None:
        """The teachers' names, and each one's settings for the Gaussian fit ``fit``."""
        self.check_names()
        self.geometry_teacher().check_choice(self, fit)
        self.semantic_teacher().check_choice(self, fit)

    def geometry_teacher(self) -> type:
        return GEOMETRY_TEACHERS[self.geometry]

    def semantic_teacher(self) -> type:
        return SEMANTIC_TEACHERS[self.semantic]


def make_teachers(choice: TeacherArgs, fit: FitConfig, device: str) -> tuple[Teacher, Teacher]:
    """The geometry and the semantic teacher of ``choice`` for the fit ``fit``, their models not loaded yet."""
    return (
        choice.geometry_teacher().from_choice(choice, fit, device),
        choice.semantic_teacher().from_choice(choice, fit, device),
    )
