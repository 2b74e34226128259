"""The simulator: tracks, scene, tire forces, MJX physics, ray-cast sensors, the brax env and its wrappers."""
