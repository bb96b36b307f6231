"""Top-down RGB frames of a :class:`~safelane.core.scene.Scene` (the env's ``rgb_array`` render mode).

The road runs left to right with the ego a third of the way in, the left lane (larger ``y``) on top, one
scale on both axes. Drawn in numpy (filled rectangles, alpha-blended where a colour has alpha < 1):
the rule's gap zone, the lane boundaries (dashed between lanes), predicted ghosts, traffic (the six
observed vehicles lighter, the vehicle hit red) and the ego; a collision step gets a red border.

    frame = render_scene(scene)          # (150, 600, 3) uint8
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Final

import numpy as np

from safelane.core.checks import check_range
from safelane.core.errors import ConfigError
from safelane.core.scene import COLLISION_COLOR, GHOST, ROLE_COLORS, ZONE_COLORS, Scene

BACKGROUND: Final = (60, 60, 60)
"""Road colour (RGB 0..255)."""

LINE_COLOR: Final = (235, 235, 235)
"""Lane boundary colour (RGB 0..255)."""

DASH_M: Final = 3.0
"""Length of a dash and of the gap after it on the boundaries between lanes [m]."""


@dataclass(frozen=True)
class View:
    """What part of the road a frame shows and at what size."""

    width_px: int = 600
    """Frame width [pixels]."""
    height_px: int = 150
    """Frame height [pixels]."""
    scale_px_per_m: float = 5.0
    """Pixels per metre on both axes."""
    ego_at: float = 1 / 3
    """Horizontal position of the ego as a fraction of the width (more road ahead than behind)."""

    def __post_init__(self) -> None:
        if not (16 <= self.width_px <= 8192 and 16 <= self.height_px <= 8192):
            raise ConfigError(f"a frame must be 16..8192 pixels each way, got "
                              f"{self.width_px}x{self.height_px}")
        if not (np.isfinite(self.scale_px_per_m) and self.scale_px_per_m > 0):
            raise ConfigError(f"scale_px_per_m must be a positive number, got {self.scale_px_per_m}")
        check_range("ego_at", self.ego_at, at_least=0.0, at_most=1.0)

    def to_px(self, x_m, y_m, centre_y_m: float) -> tuple[np.ndarray, np.ndarray]:
        """Pixel column and row of ego-frame points (``y`` up the frame)."""
        col = self.ego_at * self.width_px + np.asarray(x_m) * self.scale_px_per_m
        row = self.height_px / 2 - (np.asarray(y_m) - centre_y_m) * self.scale_px_per_m
        return col, row


def _fill(frame: np.ndarray, c0: float, c1: float, r0: float, r1: float, rgba) -> None:
    """Fill the pixel rectangle ``[c0, c1) x [r0, r1)`` (clipped), blending by the colour's alpha."""
    h, w, _ = frame.shape
    a0, a1 = max(0, int(c0 + 0.5)), min(w, int(c1 + 0.5))
    b0, b1 = max(0, int(r0 + 0.5)), min(h, int(r1 + 0.5))
    if a0 >= a1 or b0 >= b1:
        return
    rgb = np.asarray(rgba[:3], dtype=np.float32) * 255.0
    alpha = float(rgba[3]) if len(rgba) > 3 else 1.0
    patch = frame[b0:b1, a0:a1]
    if alpha >= 1.0:
        patch[...] = rgb.astype(np.uint8)
    else:
        patch[...] = (patch * (1.0 - alpha) + rgb * alpha).astype(np.uint8)


@functools.lru_cache(maxsize=16)
def _road(view: View, lane_lines_y_m: tuple[float, ...]) -> np.ndarray:
    """The empty road of a view (background and lane boundaries), drawn once per view and lanes."""
    frame = np.empty((view.height_px, view.width_px, 3), dtype=np.uint8)
    frame[...] = BACKGROUND
    ys = np.asarray(lane_lines_y_m)
    _, rows = view.to_px(0.0, ys, float(np.mean(ys[[0, -1]])))
    h, w, _ = frame.shape
    dash_px = DASH_M * view.scale_px_per_m
    dashed = ((np.arange(w) - view.ego_at * w) % (2 * dash_px)) < dash_px
    for k, row in enumerate(rows):
        r = int(round(row))
        if not 0 <= r < h:
            continue
        if k in (0, len(ys) - 1):
            frame[max(0, r - 1):r + 1] = LINE_COLOR
        else:
            frame[r, dashed] = LINE_COLOR
    frame.flags.writeable = False
    return frame


def render_scene(scene: Scene, view: View | None = None) -> np.ndarray:
    """One RGB frame of ``scene``.

    Args:
        scene: what to draw (:func:`~safelane.core.scene.build_scene`).
        view: frame size, scale and ego position; :class:`View` () by default.

    Returns:
        A ``(height_px, width_px, 3)`` uint8 array.
    """
    view = view or View()
    frame = _road(view, tuple(float(y) for y in scene.lane_lines_y_m)).copy()
    centre = float(np.mean(scene.lane_lines_y_m[[0, -1]]))
    ego_y = float(scene.boxes_m[0, 1])
    if scene.zone_m is not None:
        (c0, c1), (r0, r1) = view.to_px(np.asarray(scene.zone_m), np.asarray([ego_y + 0.9, ego_y - 0.9]),
                                        centre)
        _fill(frame, c0, c1, r0, r1, ZONE_COLORS[scene.zone_violated])
    _draw_tracks(frame, view, centre, scene.ghost_tracks)  # predicted futures under the vehicles
    colors = scene.colors()
    order = np.argsort(scene.roles != GHOST, kind="stable")  # ghosts under the vehicles
    order = np.concatenate([order[order != 0], [0]])  # the ego on top
    cols, rows = view.to_px(scene.boxes_m[:, 0], scene.boxes_m[:, 1], centre)
    half_w = scene.boxes_m[:, 2] * view.scale_px_per_m / 2
    half_h = scene.boxes_m[:, 3] * view.scale_px_per_m / 2
    for i in order:
        _fill(frame, cols[i] - half_w[i], cols[i] + half_w[i], rows[i] - half_h[i], rows[i] + half_h[i],
              colors[i])
    if scene.caption:
        _draw_caption(frame, scene.caption)
    if scene.collision:
        border = COLLISION_COLOR
        _fill(frame, 0, view.width_px, 0, 3, border)
        _fill(frame, 0, view.width_px, view.height_px - 3, view.height_px, border)
        _fill(frame, 0, 3, 0, view.height_px, border)
        _fill(frame, view.width_px - 3, view.width_px, 0, view.height_px, border)
    return frame


TRACK_MARK_M: Final = (1.2, 0.8)
"""(length, width) of a predicted position's marker [m]: a mark, not a car."""


def _draw_tracks(frame: np.ndarray, view: View, centre: float, tracks) -> None:
    """Each vehicle's predicted track: a thin line from the vehicle through its future positions.

    Each position is a small mark that fades with its step (the farther ahead, the fainter).
    """
    if not tracks:
        return
    color = ROLE_COLORS[GHOST][:3]
    horizon = max(float(t[:, 2].max()) for t in tracks)
    half_l, half_w = (m * view.scale_px_per_m / 2 for m in TRACK_MARK_M)
    for track in tracks:
        cols, rows = view.to_px(track[:, 0], track[:, 1], centre)
        for a in range(len(track) - 1):
            _line(frame, cols[a], rows[a], cols[a + 1], rows[a + 1], (*color, 0.55))
        for c, r, step in zip(cols[1:], rows[1:], track[1:, 2], strict=True):
            alpha = 0.9 - 0.65 * (step - 1) / max(horizon - 1, 1)
            _fill(frame, c - half_l, c + half_l, r - half_w, r + half_w, (*color, alpha))


def _line(frame: np.ndarray, c0: float, r0: float, c1: float, r1: float, rgba) -> None:
    """A one-pixel line from ``(c0, r0)`` to ``(c1, r1)`` (clipped), blended by the colour's alpha."""
    h, w, _ = frame.shape
    n = int(max(abs(c1 - c0), abs(r1 - r0))) + 1
    cols = np.rint(np.linspace(c0, c1, n)).astype(np.int64)
    rows = np.rint(np.linspace(r0, r1, n)).astype(np.int64)
    inside = (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
    cols, rows = cols[inside], rows[inside]
    rgb, alpha = np.asarray(rgba[:3], dtype=np.float32) * 255.0, float(rgba[3])
    frame[rows, cols] = (frame[rows, cols] * (1.0 - alpha) + rgb * alpha).astype(np.uint8)


def _draw_caption(frame: np.ndarray, text: str) -> None:
    """``text`` in the frame's top-left corner, light on a dark band (Pillow's built-in font)."""
    from PIL import Image, ImageDraw, ImageFont

    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    font = ImageFont.load_default()
    left, top, right, bottom = draw.textbbox((4, 2), text, font=font)
    draw.rectangle((0, 0, right + 4, bottom + 2), fill=(25, 25, 25))
    draw.text((4, 2), text, fill=(240, 240, 240), font=font)
    frame[...] = np.asarray(image)
