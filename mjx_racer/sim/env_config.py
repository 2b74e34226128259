"""The racing environment's options: EnvConfig, one frozen dataclass, and its validation.

    config = EnvConfig(max_steps=1000, random_start=True); config.validate()   # EnvConfigError

`make_env(track, sensors, **options)` takes these fields as keywords (sim.env).
"""

from __future__ import annotations

import dataclasses

from mjx_racer.sim import spec
from mjx_racer.sim.spec import EnvConfigError


@dataclasses.dataclass(frozen=True)
class EnvConfig:
  """Options of the racing environment (all static)."""

  timestep: float = 0.025
  """MuJoCo physics timestep, seconds."""
  substeps: int = 4
  """Physics steps per control step; env.dt = substeps * timestep."""
  max_steps: int = 2000
  """Episode length limit in control steps (truncation)."""
  lidar_range: float = 100.0
  """Laser ranges are clipped here, meters."""
  image_size: int = spec.IMAGE_SIZE
  """Camera images are image_size x image_size RGB."""
  stall_speed: float = 1.0
  """Forward speed (m/s) below which the car counts as stalled."""
  stall_steps: int = 50
  """Control steps stalled in a row (after the first stall_steps) that end the episode."""
  backward_cos: float = 0.0
  """The episode ends when cos(heading error) drops below this (driving backwards).
    It also ends off track (|trackPos| > 1), stalled, non-finite, or at max_steps
    (truncation)."""
  random_start: bool = False
  """Start at a uniformly random point of the centerline instead of points[0]."""
  start_speed: float = 0.0
  """Initial forward speed, m/s."""
  start_speed_max: float = 0.0
  """When above start_speed, each reset draws its forward speed uniformly from
    [start_speed, start_speed_max] m/s (exploring starts: with random_start, the car then
    meets every corner at every speed, not only at the speed it reaches from a standstill)."""
  reverse_prob: float = 0.0
  """Probability that a reset turns the car around to drive the circuit backwards: trackPos,
    heading error, progress, laps and the reward are then measured against the reversed
    centerline. The shipped training circuit turns mostly left (372 m of left-hand corners of
    radius under 200 m, 63 m of right-hand ones); driven backwards, its corners turn right.
    0 = always the circuit's own direction, 1 = always backwards."""
  start_history: bool = True
  """The laser and camera stacks of a reset hold the frames the car would have seen in its last
    STACK - 1 control steps had it been driving straight at its start velocity, so that a moving
    start looks moving from the first step; False = STACK copies of the first frame (the same
    thing at a standing start)."""

  def validate(self) -> None:
    """Raises EnvConfigError naming the bad option."""
    checks = [
      (self.timestep > 0, f"timestep must be > 0, got {self.timestep}"),
      (isinstance(self.substeps, int) and self.substeps >= 1, f"substeps must be an int >= 1, got {self.substeps}"),
      (isinstance(self.max_steps, int) and self.max_steps >= 1, f"max_steps must be an int >= 1, got {self.max_steps}"),
      (self.lidar_range > 0, f"lidar_range must be > 0, got {self.lidar_range}"),
      (
        isinstance(self.image_size, int) and 8 <= self.image_size <= 512,
        f"image_size must be an int in [8, 512], got {self.image_size}",
      ),
      (self.stall_steps >= 1, f"stall_steps must be >= 1, got {self.stall_steps}"),
      (0.0 <= self.reverse_prob <= 1.0, f"reverse_prob must be in [0, 1], got {self.reverse_prob}"),
      (0 <= self.start_speed <= 80, f"start_speed must be in [0, 80] m/s, got {self.start_speed}"),
      (
        self.start_speed_max == 0 or self.start_speed <= self.start_speed_max <= 80,
        f"start_speed_max must be 0 (off) or in [start_speed, 80] m/s, got {self.start_speed_max}",
      ),
    ]
    for ok, msg in checks:
      if not ok:
        raise EnvConfigError(msg)
