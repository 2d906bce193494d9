"""The paper's three-camera rig (left mirror, dashcam, right mirror), mounted from the car's size.

Mounts are in the vehicle frame (x forward, y left, z up; origin at the footprint centre on the
road) so they can be recorded as numbers beside the images (the paper feeds camera position to
the model). With L, W, H the vehicle's length, width and height and the default config:

- ``left``:  x = L/2 - 0.35·L (the A-pillar), y = +(W/2 + 0.10 m), z = 0.6·H, yaw +45° (left)
- ``dash``:  x = L/2 - 0.35·L (windscreen), y = 0,              z = 0.8·H, yaw 0 (forward)
- ``right``: x = L/2 - 0.35·L,              y = -(W/2 + 0.10 m), z = 0.6·H, yaw -45° (right)

For a 4 × 2 × 1.5 m car: left (0.6, 1.1, 0.9), dash (0.6, 0, 1.2), right (0.6, -1.1, 0.9).
All cameras share ``pitch_deg`` (negative looks down) and the same intrinsics.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from render.errors import RenderError

CAMERA_NAMES: tuple[str, ...] = ("left", "dash", "right")
MOUNT_FIELDS: tuple[str, ...] = ("x_m", "y_m", "z_m", "yaw_rad", "pitch_rad")
RENDERERS = ("tiny", "egl")


@dataclass(frozen=True, kw_only=True)
class CameraConfig:
    """Which cameras, their image size and optics, where they sit, and which renderer draws them."""

    cameras: tuple[str, ...] = CAMERA_NAMES
    width_px: int = 64
    height_px: int = 64
    fov_deg: float = 60.0  # vertical field of view
    near_m: float = 0.1
    far_m: float = 150.0
    pitch_deg: float = -2.0
    mirror_yaw_deg: float = 45.0
    mount_back_frac: float = 0.35  # mirrors and dashcam sit this fraction of the length behind the front
    mirror_out_m: float = 0.10  # mirrors stick out this far beyond the body side
    mirror_height_frac: float = 0.6
    dash_height_frac: float = 0.8
    renderer: str = "tiny"  # "tiny" (pybullet TinyRenderer, CPU) or "egl" (pybullet's EGL plugin)

    def __post_init__(self) -> None:
        unknown = [c for c in self.cameras if c not in CAMERA_NAMES]
        if unknown or not self.cameras or len(set(self.cameras)) != len(self.cameras):
            raise RenderError(f"CameraConfig.cameras must be distinct names from {CAMERA_NAMES}, got {self.cameras}")
        if self.width_px < 1 or self.height_px < 1:
            raise RenderError(f"camera image size must be positive, got {self.width_px}x{self.height_px}")
        if not 0.0 < self.fov_deg < 180.0:
            raise RenderError(f"CameraConfig.fov_deg must be in (0, 180), got {self.fov_deg}")
        if not 0.0 < self.near_m < self.far_m:
            raise RenderError(f"camera needs 0 < near_m < far_m, got {self.near_m}, {self.far_m}")
        if self.renderer not in RENDERERS:
            raise RenderError(f"CameraConfig.renderer must be one of {RENDERERS}, got {self.renderer!r}")


@dataclass(frozen=True)
class CameraMount:
    """A camera's pose in the vehicle frame (metres, radians; yaw counter-clockwise, pitch up)."""

    name: str
    x_m: float
    y_m: float
    z_m: float
    yaw_rad: float
    pitch_rad: float

    def as_tuple(self) -> tuple[float, ...]:
        return tuple(getattr(self, f) for f in MOUNT_FIELDS)


def camera_mounts(length_m: float, width_m: float, height_m: float, config: CameraConfig | None = None) -> dict[str, CameraMount]:
    """Mounts of the configured cameras for a vehicle of this size (see the module docstring)."""
    cfg = config or CameraConfig()
    x = 0.5 * length_m - cfg.mount_back_frac * length_m
    y = 0.5 * width_m + cfg.mirror_out_m
    pitch = math.radians(cfg.pitch_deg)
    yaw = math.radians(cfg.mirror_yaw_deg)
    all_mounts = {
        "left": CameraMount("left", x, y, cfg.mirror_height_frac * height_m, yaw, pitch),
        "dash": CameraMount("dash", x, 0.0, cfg.dash_height_frac * height_m, 0.0, pitch),
        "right": CameraMount("right", x, -y, cfg.mirror_height_frac * height_m, -yaw, pitch),
    }
    return {name: all_mounts[name] for name in cfg.cameras}


def mount_columns(cameras: tuple[str, ...] = CAMERA_NAMES) -> list[str]:
    """Column names of :func:`mount_vector`, e.g. ``left_x_m``."""
    return [f"{c}_{f}" for c in cameras for f in MOUNT_FIELDS]


def mount_vector(mounts: dict[str, CameraMount]) -> np.ndarray:
    """The mounts as one float32 row (in :func:`mount_columns` order) for the recorded state."""
    return np.array([v for m in mounts.values() for v in m.as_tuple()], dtype=np.float32)


def camera_world_pose(
    mount: CameraMount, centre_x: float, centre_y: float, yaw_rad: float, ground_z: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Eye position and unit viewing direction in the (local) world frame for a vehicle pose."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    eye = np.array([centre_x + c * mount.x_m - s * mount.y_m, centre_y + s * mount.x_m + c * mount.y_m, ground_z + mount.z_m])
    heading = yaw_rad + mount.yaw_rad
    cp = math.cos(mount.pitch_rad)
    direction = np.array([math.cos(heading) * cp, math.sin(heading) * cp, math.sin(mount.pitch_rad)])
    return eye, direction


class CameraRig:
    """Renders the configured cameras of one vehicle pose in one pybullet client."""

    def __init__(self, client: int, config: CameraConfig | None = None) -> None:
        from render._pybullet import load

        pybullet = load()

        self._p = pybullet
        self._client = client
        self.config = config or CameraConfig()
        cfg = self.config
        self._projection = pybullet.computeProjectionMatrixFOV(
            cfg.fov_deg, cfg.width_px / cfg.height_px, cfg.near_m, cfg.far_m
        )
        self._renderer = pybullet.ER_TINY_RENDERER
        self._plugin: int | None = None
        if cfg.renderer == "egl":
            self._plugin = _load_egl(client)
            self._renderer = pybullet.ER_BULLET_HARDWARE_OPENGL

    @property
    def projection_matrix(self) -> tuple[float, ...]:
        return self._projection

    def mounts(self, length_m: float, width_m: float, height_m: float) -> dict[str, CameraMount]:
        return camera_mounts(length_m, width_m, height_m, self.config)

    def view_matrices(
        self, centre_x: float, centre_y: float, yaw_rad: float, length_m: float, width_m: float, height_m: float,
        ground_z: float = 0.0,
    ) -> dict[str, tuple[float, ...]]:
        """pybullet view matrix per camera for a vehicle at this (local-frame) pose."""
        out = {}
        for name, mount in self.mounts(length_m, width_m, height_m).items():
            eye, direction = camera_world_pose(mount, centre_x, centre_y, yaw_rad, ground_z)
            out[name] = self._p.computeViewMatrix(eye.tolist(), (eye + direction).tolist(), [0.0, 0.0, 1.0])
        return out

    def capture(self, view_matrix: tuple[float, ...]) -> np.ndarray:
        """One RGB uint8 image (H×W×3) for a view matrix; segmentation is skipped because it costs time."""
        cfg = self.config
        _, _, rgba, _, _ = self._p.getCameraImage(
            cfg.width_px, cfg.height_px, view_matrix, self._projection,
            renderer=self._renderer, flags=self._p.ER_NO_SEGMENTATION_MASK, shadow=0,
            physicsClientId=self._client,
        )
        return np.ascontiguousarray(np.asarray(rgba, dtype=np.uint8).reshape(cfg.height_px, cfg.width_px, 4)[:, :, :3])

    def render(
        self, centre_x: float, centre_y: float, yaw_rad: float, length_m: float, width_m: float, height_m: float,
        ground_z: float = 0.0,
    ) -> dict[str, np.ndarray]:
        """{camera name: H×W×3 uint8 RGB} for a vehicle at this pose (local frame)."""
        views = self.view_matrices(centre_x, centre_y, yaw_rad, length_m, width_m, height_m, ground_z)
        return {name: self.capture(view) for name, view in views.items()}

    def close(self) -> None:
        if self._plugin is not None:
            try:
                self._p.unloadPlugin(self._plugin, physicsClientId=self._client)
            except Exception:  # the client may already be gone; nothing left to free then
                pass
            self._plugin = None


def _load_egl(client: int) -> int:
    """Load pybullet's EGL renderer plugin into ``client``; a clear error where it cannot run."""
    import importlib.util

    from render._pybullet import load

    pybullet = load()

    spec = importlib.util.find_spec("eglRenderer")
    if spec is None or not spec.origin:
        raise RenderError("renderer='egl' needs pybullet's eglRenderer plugin, which this pybullet lacks; use renderer='tiny'")
    plugin = pybullet.loadPlugin(spec.origin, "_eglRendererPlugin", physicsClientId=client)
    if plugin < 0:
        raise RenderError("renderer='egl': pybullet's EGL plugin failed to load (no EGL device?); use renderer='tiny'")
    return plugin
