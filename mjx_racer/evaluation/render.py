"""Videos of a deterministic episode (host code): MuJoCo's chase camera beside what the policy sees.

    frames, dt = rollout_frames(load_policy("runs/default"), track="testing", sensors=("laser", "camera"), steps=300)
    write_video(frames, "rollout.gif", fps=1 / dt)

Each frame is the full scene (env.to_mujoco) rendered offscreen by mujoco.Renderer
from the `chase` camera, and on its right the policy's inputs: the newest 64x64
camera frame (upscaled) and a top-down plot of the newest laser scan (19 beams
from -90 to +90 degrees, forward up). Failed sensors (not in `sensors`) read
zeros, exactly as the policy gets them, and are labelled off.
"""

from __future__ import annotations

import math
import os
import sys
import time
from typing import List, Optional, Sequence, Tuple

import jax
import numpy as np
from PIL import Image, ImageDraw

from mjx_racer.evaluation.policy import Policy
from mjx_racer.sim import spec
from mjx_racer.sim.wrappers import SensorFailure
from mjx_racer.training import config as config_lib

CHASE_SIZE = (480, 360)  # width, height of the chase view (the full scene's framebuffer is 640x480)
PANEL = 180  # side of the camera and lidar panels
LIDAR_VIEW_M = 40.0  # meters from the car to the top edge of the lidar plot
BEAM_DEG = np.linspace(
  -90.0, 90.0, spec.LASER_BEAMS
)  # raycast.make_lidar's beam angles, counter-clockwise from forward
BACKGROUND, TEXT, BEAM, HIT, CAR = (24, 24, 24), (235, 235, 235), (60, 160, 255), (255, 210, 60), (255, 80, 80)


def camera_panel(obs: dict, on: bool) -> Image.Image:
  """The newest camera frame, upscaled to PANEL x PANEL (nearest), or a labelled blank."""
  if "camera" in obs:
    img = Image.fromarray(np.asarray(obs["camera"][0], np.uint8)).resize((PANEL, PANEL), Image.NEAREST)
  else:
    img = Image.new("RGB", (PANEL, PANEL), BACKGROUND)
  label = "camera" if on else ("camera OFF" if "camera" in obs else "no camera")
  ImageDraw.Draw(img).text((4, 4), label, fill=TEXT if on else CAR)
  return img


def lidar_panel(obs: dict, on: bool, lidar_range: float) -> Image.Image:
  """Top-down plot of the newest laser scan: the car at the bottom centre, forward up."""
  img = Image.new("RGB", (PANEL, PANEL), BACKGROUND)
  draw = ImageDraw.Draw(img)
  cx, cy = PANEL / 2, PANEL - 12
  scale = (cy - 4) / min(LIDAR_VIEW_M, lidar_range)
  if "laser" in obs:
    ranges = np.asarray(obs["laser"][0], np.float64)
    for deg, r in zip(BEAM_DEG, ranges):
      a = math.radians(deg)  # + = left of the car = left in the plot
      x, y = cx - r * math.sin(a) * scale, cy - r * math.cos(a) * scale
      draw.line([(cx, cy), (x, y)], fill=BEAM)
      if 0 < r < lidar_range:
        draw.ellipse([x - 2, y - 2, x + 2, y + 2], fill=HIT)
  draw.polygon([(cx, cy - 7), (cx - 4, cy + 5), (cx + 4, cy + 5)], fill=CAR)
  label = "laser" if on else ("laser OFF" if "laser" in obs else "no laser")
  draw.text((4, 4), label, fill=TEXT if on else CAR)
  return img


def compose(chase: np.ndarray, obs: dict, ok: dict, lidar_range: float, caption: str) -> Image.Image:
  """One video frame: chase view (H, W, 3) on the left, camera over lidar on the right."""
  w, h = chase.shape[1], chase.shape[0]
  frame = Image.new("RGB", (w + PANEL, max(h, 2 * PANEL)), BACKGROUND)
  frame.paste(Image.fromarray(chase), (0, 0))
  frame.paste(camera_panel(obs, ok.get("camera", False)), (w, 0))
  frame.paste(lidar_panel(obs, ok.get("laser", False), lidar_range), (w, PANEL))
  draw = ImageDraw.Draw(frame)
  draw.rectangle([0, 0, w, 20], fill=BACKGROUND)
  draw.text((6, 5), caption, fill=TEXT)
  return frame


def rollout_frames(
  policy: Policy,
  track: Optional[str] = None,
  sensors: Optional[Sequence[str]] = None,
  steps: int = 300,
  log=lambda msg: print(msg, file=sys.stderr, flush=True),
) -> Tuple[List[Image.Image], float]:
  """Frames of one deterministic episode from the track's start.

  Args:
    policy: a loaded Policy.
    track: track name / path; None = the run's track.
    sensors: the working sensors (a subset of policy.sensors); None = all. The others fail.
    steps: at most this many control steps (the episode may end earlier).
    log: host progress printer.
  Returns:
    (frames, dt): 1 + (steps taken) PIL RGB frames (the start, then one per control step
    until done) and the env's control period in seconds.
  """
  import mujoco

  if not isinstance(steps, int) or steps < 1:
    raise ValueError(f"steps must be an int >= 1, got {steps!r}")
  working = policy.sensors if sensors is None else spec.canonical_sensors(sensors)
  extra = [s for s in working if s not in policy.sensors]
  if extra:
    raise ValueError(f"sensor {extra[0]!r} is not one of the policy's ({', '.join(policy.sensors)})")
  env = policy.make_env(track, **config_lib.eval_env_options(policy.config, max_steps=steps))
  failed = [s for s in policy.sensors if s not in working]
  wrapped = SensorFailure(env, "fixed", failed=failed)
  mask = np.array([s in working for s in policy.sensors])
  ok = {s: s in working for s in policy.sensors}
  log(f"render {env.track.name}: up to {steps} steps with {'+'.join(working)} (compiling the env step first)")
  reset, step, act = jax.jit(wrapped.reset), jax.jit(wrapped.step), jax.jit(policy.act)
  state = reset(jax.random.PRNGKey(0))
  model, data = env.to_mujoco(state)
  renderer = mujoco.Renderer(model, CHASE_SIZE[1], CHASE_SIZE[0])
  frames, t0, ret = [], time.perf_counter(), 0.0
  try:
    for t in range(steps + 1):
      if t > 0:
        state = step(state, act(state.obs, mask))
        ret += float(state.reward)
        model, data = env.to_mujoco(state)
      renderer.update_scene(data, camera="chase")
      caption = (
        f"{env.track.name}  step {t}  {float(state.metrics['speed']):5.1f} m/s  "
        f"progress {float(state.metrics['progress']):6.1f} m  return {ret:7.1f}  "
        f"sensors {'+'.join(working)}"
      )
      frames.append(compose(renderer.render(), jax.device_get(state.obs), ok, env.lidar_range, caption))
      if (t + 1) % 25 == 0:
        log(f"  frame {t + 1}/{steps + 1} ({(t + 1) / (time.perf_counter() - t0):.1f} frames/s)")
      if t > 0 and float(state.done) > 0:
        break
  finally:
    renderer.close()
  return frames, env.dt


def check_video_path(path: str) -> str:
  """'.gif' or '.mp4' (when imageio-ffmpeg is installed); else ValueError saying what works."""
  ext = os.path.splitext(path)[1].lower()
  if ext not in (".gif", ".mp4"):
    raise ValueError(f"{path}: the video must end in .gif or .mp4")
  if ext == ".mp4":
    try:
      import imageio_ffmpeg  # noqa: F401
    except ImportError:
      raise ValueError(
        f"{path}: writing .mp4 needs imageio-ffmpeg (pip install imageio-ffmpeg); use a .gif instead"
      ) from None
  return ext


def write_video(frames: Sequence[Image.Image], path: str, fps: float) -> None:
  """Writes frames as a GIF (Pillow) or an MP4 (needs the optional imageio-ffmpeg)."""
  if check_video_path(path) == ".gif":
    frames[0].save(path, save_all=True, append_images=list(frames[1:]), duration=round(1000 / fps), loop=0)
    return
  import imageio_ffmpeg

  w, h = frames[0].size
  writer = imageio_ffmpeg.write_frames(path, (w, h), fps=fps, macro_block_size=1)
  writer.send(None)
  for f in frames:
    writer.send(np.ascontiguousarray(np.asarray(f.convert("RGB"))))
  writer.close()
