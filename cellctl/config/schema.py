"""The typed shape of a cell configuration file.

Unknown keys are errors (a typo must never be silently ignored on a machine that moves).
"""

from __future__ import annotations

import ipaddress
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


class RobotSection(_Section):
    """The robot link: the IRC5 calls in over TCP (the daemon is the server)."""

    listen_host: str = Field(
        "127.0.0.1", description="address the daemon listens on for the robot (the cell PC's "
        "robot-side interface; 0.0.0.0 for all)")
    listen_port: int = Field(5115, ge=0, le=65535,
                             description="TCP port the robot connects to (0: any free port, for tests)")
    allow: list[str] = Field(
        ["127.0.0.1"], min_length=1,
        description="robot addresses or networks (CIDR) allowed to connect; any other caller "
        "is refused and logged as a fault")
    hello_timeout_s: float = Field(2.0, gt=0.0, le=60.0,
                                   description="time a new connection has to say HELLO")
    receive_timeout_s: float = Field(
        1.5, gt=0.0, le=60.0, description="no frame for this long and the session is dropped "
        "as stalled (the robot reconnects)")
    heartbeat_s: float = Field(0.25, ge=0.1, le=10.0,
                               description="period of the daemon's heartbeat to the robot")
    max_frame_rate_hz: float = Field(
        5000.0, gt=0.0, le=1e6, description="a robot sending faster than this is flooding: fault, "
        "session closed")
    gap_s: float = Field(0.05, gt=0.0, le=10.0,
                         description="a pause in the pose stream longer than this counts as a gap")
    history_s: float = Field(30.0, gt=0.0, le=3600.0,
                             description="pose history kept for lookups by exposure time")
    record: str | None = Field(
        None, description="`cellctl run` appends every message from the robot to this "
        "JSON-lines file")

    @field_validator("listen_host")
    @classmethod
    def _host(cls, value: str) -> str:
        ipaddress.ip_address(value)  # raises ValueError naming the problem
        return value

    @field_validator("allow")
    @classmethod
    def _networks(cls, value: list[str]) -> list[str]:
        for entry in value:
            ipaddress.ip_network(entry, strict=False)
        return value


class Settings(_Section):
    cell: CellSection = CellSection()
    logging: LoggingSection = LoggingSection()
    profiler: ProfilerParams = ProfilerParams()
    camera: CameraSection = CameraSection()
    robot: RobotSection = RobotSection()
