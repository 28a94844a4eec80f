"""Rendering: PyBullet camera images, top-down frames, episode plots and MP4 videos.

* :func:`render_pybullet_rgb`, :class:`FollowCamera` (:mod:`.camera`): 3-D pictures of the
  ``pybullet`` backend through PyBullet's headless TinyRenderer.
* :class:`TopDownRenderer` (:mod:`.topdown`): bird's-eye RGB frames of either backend from a
  :class:`~nmm_envs.sim.state.TeamState`; :class:`EpisodeLog` records an episode and
  :func:`plot_episode` draws it as a PNG.
* :class:`VideoRecorder` (:mod:`.video`): MP4 files (needs ``pip install "nmm_envs[video]"``).

Every frame is an ``(height, width, 3)`` uint8 RGB array, row 0 at the top. Matplotlib (Agg
canvas, no pyplot) and imageio are imported only when they are used.
"""

from .camera import OPENGL_RENDERER, TINY_RENDERER, FollowCamera, render_pybullet_rgb
from .episode import EpisodeLog, plot_episode
from .shapes import OBSTACLE_COLOR, ROBOT_COLORS
from .topdown import TopDownRenderer
from .video import VideoRecorder

__all__ = [
    "OBSTACLE_COLOR",
    "OPENGL_RENDERER",
    "ROBOT_COLORS",
    "TINY_RENDERER",
    "EpisodeLog",
    "FollowCamera",
    "TopDownRenderer",
    "VideoRecorder",
    "plot_episode",
    "render_pybullet_rgb",
]
