"""Experiment 8 (Fig. 8): where the policy looks, as gradient magnitudes of the action w.r.t.
each raw input, on a straight and in the sharpest left turn of the training circuit.

The two states are taken from the scripted reference episodes: the live state with the
smallest |curvature| under the car ('straight'), and the one with the largest left (positive)
curvature ('turn'). Saliency of an input = L2 norm over the two actions of d mu / d input, all
sensors on. Two images are written (rows: scenario x policy):
- 08_saliency_laser.png: the 10 physical inputs and the 19 laser beams (mean over the 4
  scans), whiter = larger gradient, normalized per row; colour bar physical (blue), laser (green);
- 08_saliency_camera.png: the newest camera frame with its top 20% pixels by gradient
  (L2 over the 4 frames x 3 channels) marked red.
Numbers: the share of the laser gradient on the 4 outermost beams (+-80, +-90 degrees, the
ones perpendicular to the car; chance 4/19 = 0.21) and the share of the top-20% image
pixels that lie on image edges (Sobel magnitude above its 80% quantile; chance = the edges'
share of the image, reported beside it).
"""

from __future__ import annotations

import os
import sys

import numpy as np
from PIL import Image, ImageDraw

if __package__ in (None, ""):
  sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from experiments import common, probes  # noqa: E402

STEM = "08_saliency"
TITLE = "Experiment 8 (Fig. 8): saliency of laser beams and image pixels"
VARIANTS = ("none", "sd", "sd-aux")
SCENARIOS = ("straight", "turn")
SIDE_BEAMS = (0, 1, 17, 18)
METRICS = ("side_share", "edge_overlap")
CELL, SCALE, LABEL_W = 14, 3, 170


def pick_states(curvature: np.ndarray) -> list:
  """Indices of the straight state (min |curvature|) and the sharpest left turn (max curvature)."""
  return [int(np.argmin(np.abs(curvature))), int(np.argmax(curvature))]


def top_mask(values: np.ndarray, share: float = 0.2) -> np.ndarray:
  """Boolean mask of exactly the round(share * size) largest values (ties broken by position)."""
  k = max(1, int(round(share * values.size)))
  mask = np.zeros(values.size, bool)
  mask[np.argsort(values.ravel(), kind="stable")[-k:]] = True
  return mask.reshape(values.shape)


def edge_mask(frame: np.ndarray, share: float = 0.2) -> np.ndarray:
  """Pixels whose Sobel magnitude is above its (1 - share) quantile (fewer where the image is flat)."""
  magnitude = sobel(frame.astype(np.float64).mean(-1))
  above = magnitude > np.quantile(magnitude, 1.0 - share)
  return above if above.any() else magnitude > 0


def sobel(gray: np.ndarray) -> np.ndarray:
  """Sobel gradient magnitude of a (H, W) image (edges padded)."""
  p = np.pad(gray, 1, mode="edge")
  gx = (p[:-2, 2:] + 2 * p[1:-1, 2:] + p[2:, 2:]) - (p[:-2, :-2] + 2 * p[1:-1, :-2] + p[2:, :-2])
  gy = (p[2:, :-2] + 2 * p[2:, 1:-1] + p[2:, 2:]) - (p[:-2, :-2] + 2 * p[:-2, 1:-1] + p[:-2, 2:])
  return np.hypot(gx, gy)


def saliency_numbers(sal: dict, frame: np.ndarray) -> dict:
  """Side-beam share of the laser gradient, edge overlap of the image saliency, per-pixel map."""
  beams = sal["laser"].mean(axis=0)  # (19,)
  pixels = np.sqrt(np.sum(np.square(sal["camera"]), axis=(0, 3)))  # (H, W)
  edges, salient = edge_mask(frame), top_mask(pixels)
  total = beams.sum()
  return {
    "side_share": float(beams[list(SIDE_BEAMS)].sum() / total) if total > 0 else float("nan"),
    "edge_overlap": float((salient & edges).sum() / salient.sum()),
    "beams": beams,
    "physical": sal["physical"],
    "pixels": pixels,
  }


def scenario_numbers(sal: dict, frames: np.ndarray) -> list:
  """saliency_numbers of each scenario from batched saliency {sensor: (S, ...)} and frames (S, H, W, 3)."""
  return [saliency_numbers({k: x[i] for k, x in sal.items()}, frames[i]) for i in range(len(frames))]


def laser_row(draw, y: int, label: str, physical: np.ndarray, beams: np.ndarray) -> None:
  values = np.concatenate([physical, beams])
  top = values.max()
  draw.text((4, y + 2), label[:28], fill="black")
  for i, v in enumerate(values):
    g = int(255 * v / top) if top > 0 else 0
    x = LABEL_W + i * CELL
    draw.rectangle((x, y, x + CELL - 1, y + CELL - 1), fill=(g, g, g))


def laser_image(rows: list, path: str) -> str:
  """rows: (label, physical (10,), beams (19,)); a colour bar on top marks the two sensors."""
  img = Image.new("RGB", (LABEL_W + 29 * CELL + 8, 24 + (len(rows) + 1) * (CELL + 4)), "white")
  draw = ImageDraw.Draw(img)
  draw.rectangle((LABEL_W, 14, LABEL_W + 10 * CELL - 1, 22), fill=(31, 119, 180))
  draw.rectangle((LABEL_W + 10 * CELL, 14, LABEL_W + 29 * CELL - 1, 22), fill=(44, 160, 44))
  draw.text((4, 2), "physical (blue) | laser beams -90..+90 deg (green)", fill="black")
  for i, (label, physical, beams) in enumerate(rows):
    laser_row(draw, 28 + i * (CELL + 4), label, physical, beams)
  img.save(path)
  return path


def camera_tile(frame: np.ndarray, pixels: np.ndarray, label: str) -> Image.Image:
  rgb = frame.astype(np.float64)
  mark = top_mask(pixels)
  rgb[mark] = 0.4 * rgb[mark] + 0.6 * np.array([255.0, 0.0, 0.0])
  tile = Image.fromarray(rgb.astype(np.uint8)).resize((frame.shape[1] * SCALE, frame.shape[0] * SCALE), Image.NEAREST)
  out = Image.new("RGB", (tile.width, tile.height + 14), "white")
  out.paste(tile, (0, 14))
  ImageDraw.Draw(out).text((2, 1), label[:30], fill="black")
  return out


def camera_image(grid: list, path: str) -> str:
  """grid: rows (scenarios) of tiles (policies)."""
  w, h = grid[0][0].width, grid[0][0].height
  img = Image.new("RGB", (w * max(len(r) for r in grid), h * len(grid)), "white")
  for i, row in enumerate(grid):
    for j, tile in enumerate(row):
      img.paste(tile, (j * w, i * h))
  img.save(path)
  return path


def main(profile: common.Profile, results: str) -> dict:
  """Experiment 8: saliency maps (Fig. 8)."""
  common.ensure_runs(profile, results)
  obs, curvature = probes.flat_states(probes.profile_reference(profile, "training"))
  picks = pick_states(curvature)
  states = {k: v[picks] for k, v in obs.items()}
  frames = states["camera"][:, 0]  # newest frame of each scenario (2, H, W, 3)
  table, laser_rows, tiles, claims, rows = {}, [], [[] for _ in SCENARIOS], [], []
  for algo in common.algos(profile):
    table[algo] = {}
    for v, name in common.variant_runs(profile, algo, VARIANTS):
      per_seed = [scenario_numbers(probes.input_saliency(p, states), frames) for p in common.load_run(results, name)]
      first = per_seed[0]
      table[algo][v] = {
        s: {m: common.stats([seed[i][m] for seed in per_seed]) for m in METRICS} for i, s in enumerate(SCENARIOS)
      }
      for i, s in enumerate(SCENARIOS):
        laser_rows.append((f"{s} {algo.upper()} {common.LABELS[v]}", first[i]["physical"], first[i]["beams"]))
        tiles[i].append(camera_tile(frames[i], first[i]["pixels"], f"{s} {algo.upper()} {common.LABELS[v]}"))
        rows.append(
          [algo.upper(), common.LABELS[v], s]
          + [common.fmt(table[algo][v][s][m]["mean"], table[algo][v][s][m]["std"]) for m in METRICS]
        )
    claims += claims_for(profile, algo, table[algo])
  laser_rows.sort(key=lambda r: r[0])
  laser_png = laser_image(laser_rows, os.path.join(results, f"{STEM}_laser.png"))
  camera_png = camera_image(tiles, os.path.join(results, f"{STEM}_camera.png"))
  body = (
    f"States: straight (curvature {curvature[picks[0]]:.4f} 1/m) and the sharpest left turn ('turn', curvature "
    f"{curvature[picks[1]]:.4f} 1/m) of the reference episodes on `{profile.track('training')}`. "
    "Side-beam share: part of the laser gradient on the beams at +-80 and +-90 degrees (chance 0.21). "
    "Edge overlap: part of the top-20% salient pixels on the image edges (Sobel magnitude above its 80% "
    "quantile); a random choice would get the edges' share of the image.\n\n"
  )
  chance = " and ".join(f"{edge_mask(f).mean():.2f} ({s})" for f, s in zip(frames, SCENARIOS))
  body += f"Edge pixels make up {chance} of the image.\n\n"
  body += common.md_table(["algo", "policy", "scenario", "side-beam share", "edge overlap"], rows)
  return common.finish(
    results,
    STEM,
    8,
    TITLE,
    profile,
    body,
    claims,
    [laser_png, camera_png],
    curvature=[float(curvature[i]) for i in picks],
    results=table,
  )


def claims_for(profile: common.Profile, algo: str, table: dict) -> list:
  if "none" not in table or "sd" not in table:
    return []
  out = []
  for metric, text in (
    ("side_share", "more of the laser gradient on the side beams (perpendicular to the car)"),
    ("edge_overlap", "image saliency more on the road boundary (image edges)"),
  ):
    none, sd = (_seed_means(table[v], metric) for v in ("none", "sd"))
    out.append(
      common.per_seed_claim(
        profile,
        f"{algo.upper()}: with SD, {text}",
        "Fig. 8 (qualitative)",
        none,
        sd,
        [common.multi_name(algo, v) for v in ("none", "sd")],
        direction=+1,
        unit=" (per seed: the mean of both scenarios)",
      )
    )
  return out


def _seed_means(cells: dict, metric: str) -> list:
  """Per seed, the metric's mean over the scenarios ([] unless every scenario has it for every seed)."""
  values = [cells[s][metric]["values"] for s in SCENARIOS]
  if len({len(v) for v in values}) != 1:
    return []
  return [float(x) for x in np.mean(values, axis=0)]


if __name__ == "__main__":
  sys.exit(common.cli(main))
