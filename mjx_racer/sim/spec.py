"""What the env takes and gives, in one place: sensor names, observation specs and the action size.

    spec.canonical_sensors("camera,laser")      # ('laser', 'camera'): any order, reordered
    spec.check_sensors(("laser", "camera"))     # must already be in canonical order
    spec.observation_specs(("physical", "laser"))  # {'physical': ((10,), float32), 'laser': ((4, 19), float32)}

A sensor subset is a non-empty tuple of SENSORS in their canonical order; the env, the networks,
the replay buffer, the configs and the Gymnasium adapter all use this order. Observations are
dicts keyed by sensor: the physical sensor is one vector, the laser and the camera are stacks of
their last STACK frames, newest at index 0.
"""

from __future__ import annotations

from typing import Sequence, Tuple, Union

import numpy as np

SENSORS = ("physical", "laser", "camera")
"""Canonical sensor order; everything uses a non-empty subset of it in this order."""

STACKED_SENSORS = ("laser", "camera")
"""Sensors whose observation is a stack of frames, newest at index 0."""

STACK = 4
"""Frames per stacked observation."""

PHYSICAL_SIZE = 10
"""Width of the physical sensor: [car-frame velocity (3), trackPos, heading error, 4 wheel spins, motor speed]."""

LASER_BEAMS = 19
"""Laser beams per scan, from -90 to +90 degrees, ranges in meters."""

IMAGE_SIZE = 64
"""Side of a camera image in pixels (EnvConfig.image_size's default; the camera extractor's input)."""

ACTION_SIZE = 2
"""An action is [steer, accel] in [-1, 1]^2."""
STEER, ACCEL = 0, 1
"""Indices of the action's steering and accelerator (above 0 throttle, below it brake)."""


class EnvConfigError(ValueError):
  """An environment option is invalid."""


def _names(sensors: Union[str, Sequence[str]]) -> Tuple[str, ...]:
  """A selection as a tuple of names; a string is split at commas (empty parts dropped)."""
  if isinstance(sensors, str):
    sensors = [x for x in sensors.split(",") if x]
  return tuple(sensors)


def canonical_sensors(sensors: Union[str, Sequence[str]]) -> Tuple[str, ...]:
  """A sensor selection in any order (names, or a comma-separated string) in canonical order.

  Raises EnvConfigError for an unknown sensor, an empty selection or a repeated sensor.
  """
  sensors = _names(sensors)
  unknown = [s for s in sensors if s not in SENSORS]
  if unknown:
    raise EnvConfigError(f"unknown sensor {unknown[0]!r}; allowed: a non-empty subset of {', '.join(SENSORS)}")
  if not sensors:
    raise EnvConfigError(f"the sensor set is empty; choose a non-empty subset of {', '.join(SENSORS)}")
  if len(set(sensors)) != len(sensors):
    raise EnvConfigError(f"sensor listed twice in {','.join(sensors)}")
  return tuple(s for s in SENSORS if s in sensors)


def check_sensors(sensors: Sequence[str]) -> Tuple[str, ...]:
  """A sensor subset that must already be a sequence of names in canonical order (networks, agents,
  configs), as a tuple.

  Raises EnvConfigError as canonical_sensors does, for a string, and when the order is not canonical.
  """
  if isinstance(sensors, str):
    raise EnvConfigError(f"sensors must be a sequence of sensor names, got the string {sensors!r}")
  ordered, given = canonical_sensors(sensors), tuple(sensors)
  if ordered != given:
    raise EnvConfigError(f"{given} is not in canonical order; use {ordered}")
  return ordered


def observation_specs(sensors: Sequence[str], image_size: int = IMAGE_SIZE) -> dict:
  """(shape, dtype) of one unbatched observation of each sensor.

  Args:
    sensors: a subset of SENSORS (the result keeps its order).
    image_size: side of the camera images.
  Returns:
    {sensor: (shape, dtype)}: physical ((10,), float32), laser ((4, 19), float32),
    camera ((4, H, W, 3), uint8).
  """
  specs = {
    "physical": ((PHYSICAL_SIZE,), np.float32),
    "laser": ((STACK, LASER_BEAMS), np.float32),
    "camera": ((STACK, image_size, image_size, 3), np.uint8),
  }
  return {k: specs[k] for k in sensors}
