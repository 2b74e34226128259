"""mjx_racer: multimodal sensor policies with Sensor Dropout on an MJX racing car.

    env = mjx_racer.make_env("training", sensors=("physical", "laser", "camera"))
    policy = mjx_racer.load_policy("runs/default")
"""

from mjx_racer.env import EnvConfig, EnvConfigError, RacerEnv, SENSORS, make_env
from mjx_racer.track import Track, TrackError, load_track, shipped_tracks

__all__ = ["EnvConfig", "EnvConfigError", "RacerEnv", "SENSORS", "Track", "TrackError", "load_track",
           "make_env", "shipped_tracks", "load_policy"]


def load_policy(run_dir):
    """Loads a trained policy from a run directory (see mjx_racer.policy)."""
    from mjx_racer.policy import load_policy as _load

    return _load(run_dir)
