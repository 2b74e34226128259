"""The simulator: tracks, the MuJoCo scene, tire forces, the MJX physics step, ray-cast sensors,
the brax env and its wrappers."""
