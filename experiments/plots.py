"""Figures of the experiments (host code): matplotlib when installed (the `plots` extra),
otherwise plain Pillow charts with the same content.

    line_panels("fig.png", [{"title": "DDPG", "series": [{"label": "camera", "x": xs, "y": ys, "err": sd}]}],
                xlabel="env steps", ylabel="return")

Every function takes a list of panels (drawn side by side) and writes one PNG.
Set MJX_RACER_PLOTS=pillow to force the Pillow charts.
"""

from __future__ import annotations

import os
from typing import Optional, Sequence

import numpy as np
from PIL import Image, ImageDraw

PALETTE = (
  (31, 119, 180),
  (255, 127, 14),
  (44, 160, 44),
  (214, 39, 40),
  (148, 103, 189),
  (140, 86, 75),
  (227, 119, 194),
  (127, 127, 127),
)
PANEL_W, PANEL_H, MARGIN = 420, 320, 60
COLUMNS = 3
"""Panels per row; more panels wrap onto further rows."""


def backend() -> str:
  """'matplotlib' when it can be imported (and MJX_RACER_PLOTS is not 'pillow'), else 'pillow'."""
  if os.environ.get("MJX_RACER_PLOTS", "").lower() == "pillow":
    return "pillow"
  try:
    import matplotlib  # noqa: F401
  except ImportError:
    return "pillow"
  return "matplotlib"


def _grid(n: int) -> tuple:
  """(rows, columns) of n panels."""
  cols = max(1, min(n, COLUMNS))
  return -(-max(n, 1) // cols), cols


def _figure(n: int, title: str):
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  rows, cols = _grid(n)
  fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.6 * rows), squeeze=False)
  fig.suptitle(title)
  for ax in axes.ravel()[n:]:
    ax.axis("off")
  return plt, fig, axes.ravel()[:n]


def _save(plt, fig, path: str) -> str:
  fig.tight_layout()
  fig.savefig(path, dpi=100)
  plt.close(fig)
  return path


def line_panels(path: str, panels: Sequence[dict], xlabel: str, ylabel: str, title: str = "") -> str:
  """Line plots; a series is {'label', 'x', 'y', optional 'low' and 'high'} (the band between them
  shaded, an interval around y)."""
  if backend() == "pillow":
    return _pillow(path, panels, title, _draw_lines, xlabel, ylabel)
  from matplotlib import ticker

  plt, fig, axes = _figure(len(panels), title)
  for ax, panel in zip(axes, panels):
    for s in panel["series"]:
      x, y = np.asarray(s["x"], float), np.asarray(s["y"], float)
      ax.plot(x, y, label=s["label"], marker="o", markersize=3)  # points, as the Pillow charts: a lone one shows
      if s.get("low") is not None:
        ax.fill_between(x, np.asarray(s["low"], float), np.asarray(s["high"], float), alpha=0.2)
    ax.set(title=panel["title"], xlabel=xlabel, ylabel=ylabel)
    ax.xaxis.set_major_formatter(ticker.EngFormatter(sep=""))  # 100k, not 100000 running into its neighbours
    ax.legend(fontsize=7)
  return _save(plt, fig, path)


def bar_panels(path: str, panels: Sequence[dict], ylabel: str, title: str = "") -> str:
  """Grouped bars; a panel is {'title', 'groups': [name], 'series': [{'label', 'values', optional 'low'
  and 'high'}]}, low and high an interval around each value, drawn as an error bar."""
  if backend() == "pillow":
    return _pillow(path, panels, title, _draw_bars, "", ylabel)
  plt, fig, axes = _figure(len(panels), title)
  for ax, panel in zip(axes, panels):
    groups, series = panel["groups"], panel["series"]
    width = 0.8 / max(len(series), 1)
    for i, s in enumerate(series):
      x = np.arange(len(groups)) + (i - (len(series) - 1) / 2) * width
      values = np.nan_to_num(np.asarray(s["values"], float))
      ax.bar(x, values, width, yerr=_yerr(s, values), label=s["label"])
    ax.set_xticks(np.arange(len(groups)), groups, rotation=30, ha="right", fontsize=7)
    ax.set(title=panel["title"], ylabel=ylabel)
    ax.axhline(0.0, color="black", linewidth=0.5)
    ax.legend(fontsize=7)
  return _save(plt, fig, path)


def _yerr(series: dict, values: np.ndarray):
  """matplotlib's asymmetric yerr (2, N) from a series' interval; None without one (or where
  undefined: zero length)."""
  if series.get("low") is None:
    return None
  low, high = (np.asarray(series[k], float) for k in ("low", "high"))
  return np.nan_to_num(np.stack([values - low, high - values]).clip(min=0.0))


def scatter_panels(path: str, panels: Sequence[dict], xlabel: str, ylabel: str, title: str = "") -> str:
  """Scatter plots; a panel is {'title', 'points': [{'label', 'x', 'y', optional 'color' (r, g, b)}]}."""
  if backend() == "pillow":
    return _pillow(path, panels, title, _draw_points, xlabel, ylabel)
  plt, fig, axes = _figure(len(panels), title)
  for ax, panel in zip(axes, panels):
    for i, p in enumerate(panel["points"]):
      color = np.asarray(p.get("color", PALETTE[i % len(PALETTE)])) / 255.0
      ax.scatter(p["x"], p["y"], s=8, color=color, label=p["label"], alpha=0.7)
    ax.set(title=panel["title"], xlabel=xlabel, ylabel=ylabel)
    ax.legend(fontsize=6, markerscale=2)
  return _save(plt, fig, path)


# --- Pillow fallback ------------------------------------------------------------------------
def _pillow(path: str, panels: Sequence[dict], title: str, draw_panel, xlabel: str, ylabel: str) -> str:
  rows, cols = _grid(len(panels))
  img = Image.new("RGB", (PANEL_W * cols, PANEL_H * rows + 24), "white")
  draw = ImageDraw.Draw(img)
  draw.text((8, 4), title, fill="black")
  for i, panel in enumerate(panels):
    x0, y0 = (i % cols) * PANEL_W, 24 + (i // cols) * PANEL_H
    box = (x0 + MARGIN, y0 + 20, x0 + PANEL_W - 12, y0 + PANEL_H - MARGIN)
    draw.text((box[0], y0 + 4), panel.get("title", ""), fill="black")
    draw.rectangle(box, outline="black")
    draw.text((box[0], box[3] + 32), xlabel, fill="black")
    _vertical_text(img, (x0 + 2, (box[1] + box[3]) // 2), ylabel)
    draw_panel(draw, box, panel)
  img.save(path)
  return path


def _vertical_text(img, center_left: tuple, text: str) -> None:
  """Pastes `text` turned 90 degrees counter-clockwise, its left edge at x, centred on y."""
  probe = ImageDraw.Draw(img)
  width = int(probe.textlength(text)) + 2
  label = Image.new("RGB", (width, 12), "white")
  ImageDraw.Draw(label).text((1, 0), text, fill="black")
  label = label.rotate(90, expand=True)
  x, y = center_left
  img.paste(label, (x, max(0, y - label.height // 2)))


def _range(values: Sequence[float], include_zero: bool = False) -> tuple:
  v = np.asarray([x for x in values if np.isfinite(x)], float)
  lo, hi = (float(v.min()), float(v.max())) if v.size else (0.0, 1.0)
  if include_zero:
    lo, hi = min(lo, 0.0), max(hi, 0.0)
  return (lo - 0.5, hi + 0.5) if hi - lo < 1e-12 else (lo, hi)


def _mapper(box, xr, yr):
  def to_px(x, y):
    fx = (x - xr[0]) / (xr[1] - xr[0])
    fy = (y - yr[0]) / (yr[1] - yr[0])
    return box[0] + fx * (box[2] - box[0]), box[3] - fy * (box[3] - box[1])

  return to_px


def _ticks(draw, box, xr: Optional[tuple], yr: tuple) -> None:
  for value, y in ((yr[0], box[3] - 10), (yr[1], box[1])):
    text = f"{value:.3g}"
    draw.text((box[0] - 3 - draw.textlength(text), y), text, fill="black")
  if xr is not None:
    draw.text((box[0], box[3] + 4), f"{xr[0]:.3g}", fill="black")
    draw.text((box[2] - 40, box[3] + 4), f"{xr[1]:.3g}", fill="black")


def _legend(draw, box, labels: Sequence[str], colors: Optional[Sequence] = None) -> None:
  """Colour swatches and whole labels in the top right corner, as wide as the longest label."""
  x = box[2] - 18 - max([draw.textlength(str(label)) for label in labels], default=0)
  for i, label in enumerate(labels):
    y = box[1] + 4 + 12 * i
    color = PALETTE[i % len(PALETTE)] if colors is None else colors[i]
    draw.rectangle((x, y + 2, x + 8, y + 10), fill=color)
    draw.text((x + 12, y), str(label), fill="black")


def _draw_lines(draw, box, panel) -> None:
  series = panel["series"]
  xs = [x for s in series for x in np.asarray(s["x"], float)]
  ys = [y for s in series for k in ("y", "low", "high") if s.get(k) is not None for y in np.asarray(s[k], float)]
  xr, yr = _range(xs), _range(ys)
  to_px = _mapper(box, xr, yr)
  for i, s in enumerate(series):
    pts = [to_px(x, y) for x, y in zip(np.asarray(s["x"], float), np.asarray(s["y"], float)) if np.isfinite(y)]
    if len(pts) > 1:
      draw.line(pts, fill=PALETTE[i % len(PALETTE)], width=2)
    for k in ("low", "high"):  # the band's edges, thin
      edge = [to_px(x, y) for x, y in zip(np.asarray(s["x"], float), np.asarray(s.get(k, []), float)) if np.isfinite(y)]
      if len(edge) > 1:
        draw.line(edge, fill=PALETTE[i % len(PALETTE)], width=1)
    for p in pts:
      draw.ellipse((p[0] - 2, p[1] - 2, p[0] + 2, p[1] + 2), fill=PALETTE[i % len(PALETTE)])
  _ticks(draw, box, xr, yr)
  _legend(draw, box, [s["label"] for s in series])


def _draw_bars(draw, box, panel) -> None:
  groups, series = panel["groups"], panel["series"]
  values = [
    v for s in series for k in ("values", "low", "high") if s.get(k) is not None for v in np.asarray(s[k], float)
  ]
  yr = _range(values, include_zero=True)
  to_px = _mapper(box, (0.0, float(len(groups))), yr)
  width = 0.8 / max(len(series), 1)
  for i, s in enumerate(series):
    for g, v in enumerate(np.asarray(s["values"], float)):
      if not np.isfinite(v):
        continue
      x0 = g + 0.1 + i * width
      (px0, py0), (px1, py1) = to_px(x0, 0.0), to_px(x0 + width, v)
      draw.rectangle((px0, min(py0, py1), px1, max(py0, py1)), fill=PALETTE[i % len(PALETTE)])
      if s.get("low") is not None and np.isfinite(s["low"][g]) and np.isfinite(s["high"][g]):
        (cx, lo), (_, hi) = to_px(x0 + width / 2, s["low"][g]), to_px(x0 + width / 2, s["high"][g])
        draw.line((cx, lo, cx, hi), fill="black", width=1)
  slot = (box[2] - box[0]) / max(len(groups), 1)
  rows = max(1, min(3, int(max([draw.textlength(str(n)) for n in groups], default=0) // slot) + 1))
  for g, name in enumerate(groups):
    draw.text((to_px(g + 0.1, yr[0])[0], box[3] + 4 + 10 * (g % rows)), str(name), fill="black")
  zero = to_px(0.0, 0.0)[1]
  draw.line((box[0], zero, box[2], zero), fill="black")
  _ticks(draw, box, None, yr)
  _legend(draw, box, [s["label"] for s in series])


def _draw_points(draw, box, panel) -> None:
  points = panel["points"]
  xr = _range([x for p in points for x in np.asarray(p["x"], float)])
  yr = _range([y for p in points for y in np.asarray(p["y"], float)])
  to_px = _mapper(box, xr, yr)
  for i, p in enumerate(points):
    color = tuple(p.get("color", PALETTE[i % len(PALETTE)]))
    for x, y in zip(np.asarray(p["x"], float), np.asarray(p["y"], float)):
      if np.isfinite(x) and np.isfinite(y):
        px, py = to_px(x, y)
        draw.ellipse((px - 2, py - 2, px + 2, py + 2), fill=color)
  _ticks(draw, box, xr, yr)
  _legend(
    draw,
    box,
    [p["label"] for p in points],
    [tuple(p.get("color", PALETTE[i % len(PALETTE)])) for i, p in enumerate(points)],
  )
