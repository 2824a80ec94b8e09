"""The frames of a rendered episode video: tiles (a title, the picture, a reward strip under it) in rows,
and writing them as MP4 or GIF (imageio).

A tile's strip shows the reward obtained per step (a line) and, where the episode holds them, the
planner's predicted reward (dots), with a cursor at the frame's step and the rest of the episode dimmed.
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import numpy as np

GAP = 4
"""Pixels between and around the tiles."""
MAX_COLUMNS = 4
"""Tiles per row; more episodes wrap into further rows."""

_BG, _FG, _GRID = (22, 22, 26), (235, 235, 235), (70, 70, 78)
_OBTAINED, _PREDICTED = (90, 170, 255), (255, 150, 40)
_DIM = 0.35  # brightness of the strip ahead of the cursor

def _font(px: int):
    from PIL import ImageFont
    try:
        return ImageFont.load_default(size=px)
    except TypeError:  # Pillow < 10.1: one bitmap size
        return ImageFont.load_default()


def _font_px(height: int) -> int:
    return max(9, min(14, height // 18))


def _title_h(height: int) -> int:
    return 2 * (_font_px(height) + 3) + 4


def _strip_h(height: int) -> int:
    return _font_px(height) + 6 + max(28, height // 4)


def frame_size(n_episodes: int, width: int, height: int) -> tuple[int, int]:
    """(rows, columns) of pixels of a video's frame tiling ``n_episodes`` pictures of width x height (even
    numbers, as H.264 needs)."""
    cols = min(n_episodes, MAX_COLUMNS)
    rows = math.ceil(n_episodes / cols)
    h = rows * (_title_h(height) + height + _strip_h(height)) + (rows + 1) * GAP
    w = cols * width + (cols + 1) * GAP
    return h + h % 2, w + w % 2


class Tile:
    """One episode's picture with its title above and its reward strip below, per frame."""

    def __init__(self, ep, frames: list[np.ndarray], n_steps: int, width: int, height: int):
        """ep: a warpmb.render.StoredEpisode; frames: its pictures, (height, width, 3) uint8 each."""
        from PIL import Image, ImageDraw
        self.ep, self.frames, self.n = ep, frames, n_steps
        self.w, self.h, self.px = width, height, _font_px(height)
        self.font = _font(self.px)
        title = Image.new("RGB", (width, _title_h(height)), _BG)
        d = ImageDraw.Draw(title)
        d.text((2, 2), ep.title, fill=_FG, font=self.font)
        d.text((2, 2 + self.px + 3), f"normalized reward {ep.normalized_reward:.0f}", fill=_FG, font=self.font)
        self.title = np.asarray(title)
        self.head_h = self.px + 6
        self.plot_h = _strip_h(height) - self.head_h
        plot = Image.new("RGB", (width, self.plot_h), _BG)
        d = ImageDraw.Draw(plot)
        for r in (0.0, 1.0):
            d.line([(0, self._y(r)), (width - 1, self._y(r))], fill=_GRID)
        pts = list(zip(self._x(np.arange(n_steps)), map(self._y, ep.rewards[:n_steps])))
        d.line(pts if len(pts) > 1 else pts * 2, fill=_OBTAINED, width=2)
        shown = ep.predicted_at <= n_steps - 1  # (dots over the line: where they agree, both show)
        for x, r in zip(self._x(ep.predicted_at[shown]), ep.predicted[shown]):
            y = self._y(r)
            d.rectangle([x - 1, y - 1, x, y], fill=_PREDICTED)
        self.plot = np.asarray(plot)

    def _x(self, reward_index: np.ndarray) -> list[float]:
        """Column of the reward after action j: its time, (j + 1) control steps."""
        return list((np.asarray(reward_index, dtype=np.float64) + 1.0) / self.n * (self.w - 1))

    def _y(self, r: float) -> float:
        r = min(1.05, max(-0.05, float(r))) if np.isfinite(r) else -0.05
        return 2 + (1.0 - r) * (self.plot_h - 5)

    def draw(self, frame: int, step: int) -> np.ndarray:
        """(title + height + strip, width, 3): the picture of state ``step`` (frame ``frame``)."""
        from PIL import Image, ImageDraw
        step = min(step, self.n)
        head = Image.new("RGB", (self.w, self.head_h), _BG)
        d = ImageDraw.Draw(head)
        x = 2
        parts = [(f"t={step * self.ep.control_dt:.2f}s ", _FG)]
        if step > 0:
            parts.append((f"reward {self.ep.rewards[step - 1]:.2f} ", _OBTAINED))
        past = self.ep.predicted_at <= step - 1
        if past.any():
            parts.append((f"pred {self.ep.predicted[past][-1]:.2f}", _PREDICTED))
        for text, color in parts:
            d.text((x, 2), text, fill=color, font=self.font)
            x += d.textlength(text, font=self.font)
        plot = self.plot.copy()
        cursor = int(round(step / self.n * (self.w - 1)))
        plot[:, cursor + 1:] = (plot[:, cursor + 1:] * _DIM).astype(np.uint8)
        plot[:, cursor] = _FG
        picture = self.frames[min(frame, len(self.frames) - 1)]
        return np.concatenate([self.title, picture, np.asarray(head), plot], axis=0)


def compose(tiles: list[Tile], n_frames: int, stride: int) -> list[np.ndarray]:
    """The video's frames: the tiles in rows of MAX_COLUMNS, in the order given."""
    h, w = frame_size(len(tiles), tiles[0].w, tiles[0].h)
    cols = min(len(tiles), MAX_COLUMNS)
    out = []
    for f in range(n_frames):
        frame = np.empty((h, w, 3), dtype=np.uint8)
        frame[:] = _BG
        for i, tile in enumerate(tiles):
            t = tile.draw(f, f * stride)
            y = GAP + (i // cols) * (t.shape[0] + GAP)
            x = GAP + (i % cols) * (tile.w + GAP)
            frame[y:y + t.shape[0], x:x + tile.w] = t
        out.append(frame)
    return out


def write_video(frames: list[np.ndarray], path: Path, fps: float) -> None:
    """Writes ``frames`` as an MP4 (H.264) or GIF at ``fps``, atomically (a temporary file renamed)."""
    import imageio.v3 as iio

    from .storage import current_umask
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix.lower())
    os.close(fd)
    try:
        if path.suffix.lower() == ".gif":
            iio.imwrite(tmp, frames, extension=".gif", duration=round(1000.0 / fps), loop=0)
        else:
            iio.imwrite(tmp, frames, extension=".mp4", fps=fps, codec="libx264", pixelformat="yuv420p",
                        macro_block_size=2, ffmpeg_log_level="error")
        os.chmod(tmp, 0o666 & ~current_umask())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise

