"""Pictures for people (host code): top-down track previews."""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from mjx_racer.sim import scene as scene_lib
from mjx_racer.sim.track import Track


def track_preview(track: Track, size: int = 900) -> Image.Image:
  """Top-down picture of the baked ground, the walls, the start and the driving direction."""
  ground = scene_lib.bake_ground(track, max_size=size, min_texel=0.02)
  img = Image.fromarray(ground.rgb()).convert("RGB")
  draw = ImageDraw.Draw(img)
  top = ground.lo[1] + ground.labels.shape[0] * ground.texel

  def px(p):
    return ((p[0] - ground.lo[0]) / ground.texel, (top - p[1]) / ground.texel)

  left, right = scene_lib.wall_sides(track)
  for segs in (left, right):
    for a, b in segs:
      draw.line([px(a), px(b)], fill=tuple(int(v) for v in scene_lib.WALL_RGB), width=2)
  p0, heading = track.start_pose
  tip = p0 + 0.08 * track.length**0.5 * 10 * np.array([np.cos(heading), np.sin(heading)])
  draw.line([px(p0), px(tip)], fill=(255, 255, 255), width=3)
  draw.ellipse([px(p0)[0] - 5, px(p0)[1] - 5, px(p0)[0] + 5, px(p0)[1] + 5], outline=(255, 255, 255), width=2)
  text = f"{track.name}: {track.length:.0f} m, width {track.width:g} m, min radius {track.min_radius:.1f} m"
  draw.rectangle([0, 0, 8 + 6 * len(text), 16], fill=(0, 0, 0))
  draw.text((4, 3), text, fill=(255, 255, 255))
  return img
