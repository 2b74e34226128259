"""Camera vs mujoco.Renderer at camera 'front' on the full scene (env.to_mujoco), random on-track poses."""

import mujoco
import numpy as np
import pytest
from PIL import Image

from conftest import BATCH, place, random_poses, unbatch, zeros_action

N_POSES = 24
TOLERANCE = 40  # per channel, out of 255
MIN_AGREEMENT = 0.90


@pytest.fixture(scope="module")
def renderer(tiny):
  size = tiny.env.config.image_size
  r = mujoco.Renderer(tiny.env.scene.full, size, size)
  yield r
  r.close()


@pytest.fixture(scope="module")
def frames(tiny, tiny_reset_state, renderer):
  """(ours, mujoco's) images (N, H, W, 3) uint8 at N_POSES random on-track poses."""
  ours, ref = [], []
  for chunk in range(0, N_POSES, BATCH):
    poses = random_poses(tiny.env.track, BATCH, seed=100 + chunk, yaw_deg=45.0)
    state = tiny.step(place(tiny_reset_state, tiny.env, poses), zeros_action())
    images = np.asarray(state.obs["camera"][:, 0])
    for b in range(min(BATCH, N_POSES - chunk)):
      m, d = tiny.env.to_mujoco(unbatch(state, b))
      renderer.update_scene(d, camera="front")
      ref.append(renderer.render().copy())
      ours.append(images[b])
  return np.array(ours), np.array(ref)


def _save_side_by_side(ours, ref, path):
  diff = (np.abs(ours.astype(int) - ref.astype(int)).max(-1) > TOLERANCE).astype(np.uint8) * 255
  row = np.concatenate([ours, ref, np.repeat(diff[..., None], 3, -1)], axis=1)
  Image.fromarray(row).resize((row.shape[1] * 4, row.shape[0] * 4), Image.NEAREST).save(path)


def test_camera_matches_mujoco_renderer(frames):
  ours, ref = frames
  assert ours.shape == ref.shape and ours.dtype == np.uint8
  close = np.all(np.abs(ours.astype(int) - ref.astype(int)) <= TOLERANCE, axis=-1)  # (N, H, W)
  agreement = close.mean(axis=(1, 2))
  bad = np.nonzero(agreement < MIN_AGREEMENT)[0]
  for i in bad:
    _save_side_by_side(ours[i], ref[i], f"/tmp/camera_mismatch_{i}.png")
  assert len(bad) == 0, (
    f"{len(bad)}/{len(ours)} poses below {MIN_AGREEMENT:.0%} agreement "
    f"(worst {agreement.min():.1%}); side-by-side (ours | mujoco | diff) in "
    f"/tmp/camera_mismatch_<i>.png for i in {bad.tolist()}"
  )


def test_camera_sees_sky_ground_and_walls(frames):
  """Not a blank image: the scene's colours are all there somewhere (else the comparison is vacuous)."""
  from mjx_racer.sim import scene as scene_lib

  ours, _ = frames
  for name, rgb in (
    ("sky", scene_lib.SKY_RGB),
    ("wall", scene_lib.WALL_RGB),
    ("asphalt", scene_lib.PALETTE[scene_lib.ASPHALT]),
  ):
    share = np.all(np.abs(ours.astype(int) - rgb.astype(int)) <= 10, axis=-1).mean()
    assert share > 0.02, f"{name} covers only {share:.1%} of the camera pixels"
  assert ours.std(axis=(1, 2, 3)).min() > 5.0, "some frame is nearly uniform"
