"""mjx_racer: multimodal sensor policies with Sensor Dropout on an MJX racing car.

env = mjx_racer.make_env("training", sensors=("physical", "laser", "camera"))
policy = mjx_racer.load_policy("runs/default")
"""

import contextlib
import io
import os

if "DISPLAY" not in os.environ:  # headless: MuJoCo's offscreen renderer needs EGL (read when mujoco is imported)
  os.environ.setdefault("MUJOCO_GL", "egl")

with contextlib.redirect_stdout(io.StringIO()):  # mujoco.mjx prints a notice when MuJoCo Warp (GPU) is absent
  from mujoco import mjx  # noqa: F401

from mjx_racer.sim.env import RacerEnv, make_env
from mjx_racer.sim.env_config import EnvConfig
from mjx_racer.sim.spec import SENSORS, EnvConfigError
from mjx_racer.sim.track import Track, TrackError, load_track, shipped_tracks

__all__ = [
  "EnvConfig",
  "EnvConfigError",
  "RacerEnv",
  "SENSORS",
  "Track",
  "TrackError",
  "load_track",
  "make_env",
  "shipped_tracks",
  "load_policy",
]


def load_policy(run_dir, seed=0, which="last"):
  """Loads a trained policy from a run directory: its last checkpoint or, with which="best",
  its best training evaluation (see mjx_racer.evaluation.policy.load_policy)."""
  from mjx_racer.evaluation.policy import load_policy as _load

  return _load(run_dir, seed, which)
