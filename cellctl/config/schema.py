"""The typed shape of a cell configuration file.

Unknown keys are errors (a typo must never be silently ignored on a machine that moves).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from cellctl.profiler.params import ProfilerParams

Matrix4 = list[list[float]]
IDENTITY4: Matrix4 = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0],
                      [0.0, 0.0, 0.0, 1.0]]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class CellSection(_Section):
    name: str = Field("sim-cell", min_length=1, max_length=64, description="shown in logs and reports")


class LoggingSection(_Section):
    format: Literal["auto", "console", "json"] = Field(
        "auto", description="'auto' is console on a terminal, JSON lines otherwise"
    )
    level: Literal["debug", "info", "warning", "error"] = "info"


class CameraSection(_Section):
    plane_correction: Matrix4 = Field(
        IDENTITY4,
        json_schema_extra={"allowed": "a 4x4 matrix: 4 lists of 4 numbers"},
        description="rigid 4x4 applied after T_world_camera so z=0 is the substrate "
        "(printed by `cellctl calibrate plane`)",
    )

    @field_validator("plane_correction")
    @classmethod
    def _rigid(cls, value: Matrix4) -> Matrix4:
        if len(value) != 4 or any(len(row) != 4 for row in value):
            raise ValueError("must be 4 rows of 4 numbers")
        m = np.asarray(value, dtype=float)
        rot = m[:3, :3]
        if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
            raise ValueError("last row must be [0, 0, 0, 1]")
        if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-4) or np.linalg.det(rot) < 0:
            raise ValueError("upper-left 3x3 must be a rotation (orthonormal, det +1)")
        return value


class Settings(_Section):
    cell: CellSection = CellSection()
    logging: LoggingSection = LoggingSection()
    profiler: ProfilerParams = ProfilerParams()
    camera: CameraSection = CameraSection()
