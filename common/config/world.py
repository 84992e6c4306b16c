"""Config of the simulated world: physics rates, solver, ground, sensors, the fall test."""

from __future__ import annotations

import hashlib
from pathlib import Path

from pydantic import Field, field_validator, model_validator

from demewalk.common.config.base import Section
from demewalk.common.resources import ROBOT_SHA256_FILE
from demewalk.common.robot import DEFAULT_URDF


def urdf_sha256(path: str | Path) -> str:
    """SHA-256 hex digest of a robot description file."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def shipped_urdf_sha256() -> str:
    """The digest recorded beside the shipped robot (dexter.urdf.sha256), the robot the default config
    names; without that file, the digest of the shipped robot as it is ("" if it is missing too)."""
    if ROBOT_SHA256_FILE.is_file():
        return ROBOT_SHA256_FILE.read_text().split()[0]
    return urdf_sha256(DEFAULT_URDF) if DEFAULT_URDF.is_file() else ""


def shipped_robot_intact() -> bool:
    """Whether the shipped robot is there and is the one recorded with it: only then can the config's
    walk be checked against it (when it is not, WorldConfig.robot_file says so before any use)."""
    return DEFAULT_URDF.is_file() and urdf_sha256(DEFAULT_URDF) == shipped_urdf_sha256()


class WorldConfig(Section):
    """PyBullet world settings. The controller runs every control_dt_s, physics every 1/physics_hz."""

    urdf_path: str = Field(default="", description="robot URDF; empty means the shipped dexter.urdf")
    urdf_sha256: str = Field(
        default="",
        description=(
            "SHA-256 of the robot description, filled in from the file: the config digest then names the "
            "robot, and a worker whose URDF differs refuses the run's jobs"
        ),
    )
    physics_hz: int = Field(default=500, gt=0, le=20000)
    control_dt_s: float = Field(default=0.01, gt=0.0, le=0.1)
    solver_iterations: int = Field(default=10, ge=1, le=500)
    gravity_m_s2: float = Field(default=9.81, ge=0.0, le=30.0)
    ground_friction: float = Field(default=0.9, ge=0.0, le=5.0)
    foot_friction: float = Field(default=0.9, ge=0.0, le=5.0)
    foot_spinning_friction_m: float = Field(
        default=0.06,
        ge=0.0,
        le=1.0,
        description=(
            "torsional friction of each sole contact point (m: the torque about the contact normal it "
            "resists is this times the ground friction times the normal force). A rigid box foot that "
            "rolls onto an edge or corner touches the ground at one or two points, about which it would "
            "otherwise pivot freely; 0.06 gives the torsional friction of the flat 22 x 11 cm sole under "
            "uniform pressure (friction times its mean radius, 0.065 m). 0: none, as before it existed"
        ),
    )
    imu_accel_noise_m_s2: float = Field(default=0.0, ge=0.0)
    imu_gyro_noise_rad_s: float = Field(default=0.0, ge=0.0)
    joint_angle_noise_rad: float = Field(default=0.0, ge=0.0)
    fall_torso_height_m: float = Field(default=0.75, gt=0.0, description="torso COM below this is a fall")
    fall_tilt_rad: float = Field(default=0.9, gt=0.0, le=3.2, description="torso tilt beyond this is a fall")
    max_joint_speed_rad_s: float = Field(default=60.0, gt=0.0, description="beyond this: diverged")

    @model_validator(mode="before")
    @classmethod
    def _hash_urdf(cls, data: object) -> object:
        if isinstance(data, dict) and not data.get("urdf_sha256"):
            if not data.get("urdf_path"):  # the shipped robot: the one recorded with it, not whatever is there
                data = {**data, "urdf_sha256": shipped_urdf_sha256()}
            elif Path(data["urdf_path"]).is_file():
                data = {**data, "urdf_sha256": urdf_sha256(data["urdf_path"])}
        return data

    @field_validator("urdf_path")
    @classmethod
    def _urdf_exists(cls, v: str) -> str:
        if v and not Path(v).is_file():
            raise ValueError(f"URDF file {v!r} does not exist")
        return v

    @model_validator(mode="after")
    def _control_is_whole_multiple(self) -> WorldConfig:
        ratio = self.control_dt_s * self.physics_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(
                f"control_dt_s={self.control_dt_s} is not a whole multiple of the physics step "
                f"1/physics_hz={1.0 / self.physics_hz:g} s"
            )
        return self

    @property
    def physics_dt_s(self) -> float:
        return 1.0 / self.physics_hz

    @property
    def steps_per_control(self) -> int:
        return round(self.control_dt_s * self.physics_hz)

    @property
    def urdf(self) -> Path:
        return Path(self.urdf_path) if self.urdf_path else DEFAULT_URDF

    def robot_file(self) -> Path:
        """The robot file, checked: it exists and (when urdf_sha256 is set) has that SHA-256.

        Every command that loads the robot checks it here before it starts; a missing or altered
        file is a ConfigError of one line that names it.
        """
        from demewalk.common.config import ConfigError  # lazily: that package imports this module

        path = self.urdf
        whose = "world.urdf_path" if self.urdf_path else "the robot shipped with demewalk"
        if not path.is_file():
            raise ConfigError(f"robot file {str(path)!r} ({whose}) does not exist")
        if self.urdf_sha256 and (have := urdf_sha256(path)) != self.urdf_sha256:
            raise ConfigError(
                f"robot file {str(path)!r} ({whose}) is not the one this config was made with: its SHA-256 is "
                f"{have[:12]}..., world.urdf_sha256 is {self.urdf_sha256[:12]}... (regenerate it with "
                "urdf/make_dexter.py or reinstall demewalk, or name the run's robot with world.urdf_path)"
            )
        return path
