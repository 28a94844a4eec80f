"""Off-screen PyBullet camera images (TinyRenderer: CPU only, works in DIRECT mode).

:func:`render_pybullet_rgb` takes one picture of a PyBullet world from an orbit camera aimed at
a point; :class:`FollowCamera` aims it at the team's centroid and follows it smoothly, which is
what ``render_mode="rgb_array"`` videos of the ``pybullet`` backend use.

Camera conventions are PyBullet's (``computeViewMatrixFromYawPitchRoll`` with z up): ``yaw``
(deg) turns the camera about the vertical axis through the target (0: the camera looks along
+y; -90: along +x, i.e. from behind a team driving along +x), ``pitch`` (deg, negative: from
above) tilts it, ``distance`` (m) is its distance to the target. Pixels are (row, column) with
row 0 at the top.

Speed: the TinyRenderer is a software rasteriser; a 480x360 frame of the paper's three-robot
scenes costs about 50 ms on one core without shadows and about twice that with them.
"""

from __future__ import annotations

import numpy as np

__all__ = ["render_pybullet_rgb", "FollowCamera", "TINY_RENDERER", "OPENGL_RENDERER"]

TINY_RENDERER = "tiny"
"""Select PyBullet's CPU software renderer (headless; the default)."""
OPENGL_RENDERER = "opengl"
"""Select PyBullet's hardware OpenGL renderer (needs a GUI connection or the EGL plugin)."""


def _renderer_flag(renderer) -> int:
    import pybullet

    if renderer in (TINY_RENDERER, pybullet.ER_TINY_RENDERER):
        return pybullet.ER_TINY_RENDERER
    if renderer in (OPENGL_RENDERER, pybullet.ER_BULLET_HARDWARE_OPENGL):
        return pybullet.ER_BULLET_HARDWARE_OPENGL
    raise ValueError(
        f"renderer must be {TINY_RENDERER!r} or {OPENGL_RENDERER!r} (or the pybullet.ER_* "
        f"constant), got {renderer!r}"
    )


def _check_size(width, height) -> tuple[int, int]:
    for name, v in (("width", width), ("height", height)):
        if not (isinstance(v, (int, np.integer)) and v > 0):
            raise ValueError(f"{name} must be a positive int, got {v!r}")
    return int(width), int(height)


def render_pybullet_rgb(
    client,
    target_xy,
    width: int = 640,
    height: int = 480,
    distance: float = 4.5,
    yaw: float = -60.0,
    pitch: float = -45.0,
    renderer=TINY_RENDERER,
    target_z: float = 0.3,
    fov: float = 60.0,
    shadow: bool = False,
) -> np.ndarray:
    """One RGB image of a PyBullet world.

    Parameters
    ----------
    client : pybullet_utils.bullet_client.BulletClient or int
        The world's client (``PyBulletWorld.client``) or a raw physics client id.
    target_xy : array (2,)
        Point the camera looks at, world x/y in m (``target_z`` above the ground).
    width, height : int
        Image size, px.
    distance : float
        Camera distance to the target, m.
    yaw, pitch : float
        Camera orientation about the target, deg (see the module docstring).
    renderer : {"tiny", "opengl"} or pybullet.ER_* constant
        ``"tiny"`` (the default) works headless in DIRECT mode.
    target_z : float
        Height of the target point, m.
    fov : float
        Vertical field of view, deg.
    shadow : bool
        Cast shadows (TinyRenderer: about twice the cost).

    Returns
    -------
    ndarray (height, width, 3) of uint8
        The image, row 0 at the top.
    """
    width, height = _check_size(width, height)
    target = np.asarray(target_xy, dtype=float).reshape(-1)
    if target.shape != (2,) or not np.all(np.isfinite(target)):
        raise ValueError(f"target_xy must be 2 finite numbers, got {target_xy!r}")
    if not (np.isfinite(distance) and distance > 0):
        raise ValueError(f"distance must be positive, got {distance!r}")
    import pybullet

    flag = _renderer_flag(renderer)
    if isinstance(client, (int, np.integer)):
        kw = {"physicsClientId": int(client)}
        api = pybullet
    else:
        kw, api = {}, client
    view = api.computeViewMatrixFromYawPitchRoll(
        [float(target[0]), float(target[1]), float(target_z)],
        float(distance),
        float(yaw),
        float(pitch),
        0.0,
        2,
        **kw,
    )
    proj = api.computeProjectionMatrixFOV(
        float(fov), width / height, 0.05, 20.0 * float(distance) + 10.0, **kw
    )
    out = api.getCameraImage(
        width,
        height,
        view,
        proj,
        renderer=flag,
        shadow=int(bool(shadow)),
        flags=pybullet.ER_NO_SEGMENTATION_MASK,
        **kw,
    )
    rgba = np.asarray(out[2], dtype=np.uint8).reshape(height, width, 4)
    return np.ascontiguousarray(rgba[..., :3])


class FollowCamera:
    """An orbit camera that follows the team's centroid smoothly.

    The centroid is the mean of every robot's EE and base look-ahead point. Each
    :meth:`update` moves the camera's target a fraction ``smoothing`` of the way towards it
    (exponential smoothing per frame; 1 jumps straight there); the first update after
    construction or :meth:`reset` jumps.

    Parameters
    ----------
    width, height : int
        Image size, px.
    distance : float
        Camera distance to the target, m.
    yaw, pitch : float
        Camera orientation, deg (see the module docstring).
    smoothing : float
        Fraction in (0, 1] of the remaining way the target moves per frame.
    **render_kwargs
        Passed on to :func:`render_pybullet_rgb` (``renderer``, ``fov``, ``shadow``,
        ``target_z``).

    Examples
    --------
    >>> cam = FollowCamera(480, 360)                  # doctest: +SKIP
    >>> rgb = cam.render(world.client, world.state())  # doctest: +SKIP
    """

    def __init__(
        self,
        width: int = 640,
        height: int = 480,
        distance: float = 4.5,
        yaw: float = -60.0,
        pitch: float = -45.0,
        smoothing: float = 0.2,
        **render_kwargs,
    ):
        self.width, self.height = _check_size(width, height)
        if not (0.0 < smoothing <= 1.0):
            raise ValueError(f"smoothing must lie in (0, 1], got {smoothing!r}")
        if not (np.isfinite(distance) and distance > 0):
            raise ValueError(f"distance must be positive, got {distance!r}")
        unknown = set(render_kwargs) - {"renderer", "fov", "shadow", "target_z"}
        if unknown:
            raise TypeError(f"FollowCamera got unexpected keyword(s) {sorted(unknown)}")
        self.distance = float(distance)
        self.yaw = float(yaw)
        self.pitch = float(pitch)
        self.smoothing = float(smoothing)
        self.render_kwargs = render_kwargs
        self._target: np.ndarray | None = None

    @staticmethod
    def centroid(state) -> np.ndarray:
        """Mean of the EE and base look-ahead positions of a TeamState, (2,), m."""
        return np.concatenate([state.ee_pos, state.base_pos]).mean(axis=0)

    @property
    def target(self) -> np.ndarray | None:
        """The current target (2,), m; None before the first update."""
        return None if self._target is None else self._target.copy()

    def reset(self) -> None:
        """Forget the target: the next update jumps to the centroid."""
        self._target = None

    def update(self, state) -> np.ndarray:
        """Move the target towards the centroid of ``state`` and return it, (2,), m."""
        c = self.centroid(state)
        if self._target is None:
            self._target = c
        else:
            self._target = self._target + self.smoothing * (c - self._target)
        return self._target.copy()

    def render(self, client, state) -> np.ndarray:
        """Update the target from ``state`` and return the image, (height, width, 3) uint8."""
        target = self.update(state)
        return render_pybullet_rgb(
            client,
            target,
            self.width,
            self.height,
            distance=self.distance,
            yaw=self.yaw,
            pitch=self.pitch,
            **self.render_kwargs,
        )
