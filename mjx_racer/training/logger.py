"""Host-side run logging: RUN/metrics.csv, TensorBoard events, the live progress line.

metrics.csv has one row per seed per logging interval (column `seed`), so K seeds
give K rows with the same env_steps. Its position (rows written) and the
interval accumulator are part of every checkpoint (`state()` / `Logger(...,
state=...)`), so a resumed run truncates the file back to the checkpoint and
appends exactly the rows the uninterrupted run would have written (only
wall_time_s and steps_per_s differ).
"""

from __future__ import annotations

import csv
import io
import math
import os
import sys
import time

import numpy as np

from mjx_racer.training.checkpoint import write_atomic

COLUMNS = (
  "seed",
  "env_steps",
  "wall_time_s",
  "steps_per_s",
  "episodes",
  "episode_return",
  "episode_laps",
  "episode_progress",
  "reward_mean",
  "noise_scale",
  "critic_loss",
  "actor_loss",
  "aux_loss",
  "q_mean",
  "target_q_mean",
  "critic_grad_norm",
  "actor_grad_norm",
  "eval_return",
  "eval_laps",
  "eval_lap_time",
  "eval_progress",
  "eval_steps",
  "nonfinite_steps",
)
"""metrics.csv columns. episode_* are means over envs of each env's last completed episode;
losses and the gradient norms (before any clipping; NAF: critic = its V-and-L network, actor = mu)
are means over the interval's updates; eval_* are filled on rows whose interval ran an
evaluation; steps_per_s counts env steps of all seeds together; nonfinite_steps counts env steps
whose physics turned non-finite (that env was reset and the transition not kept for learning)."""

SUMMED = ("episodes", "nonfinite_steps")
AVERAGED = (
  "reward_mean",
  "critic_loss",
  "actor_loss",
  "aux_loss",
  "q_mean",
  "target_q_mean",
  "critic_grad_norm",
  "actor_grad_norm",
)
LATEST = ("episode_return", "episode_laps", "episode_progress", "noise_scale")


class Logger:
  """Writes metrics rows, TensorBoard scalars and a carriage-return progress line (host only)."""

  def __init__(
    self, run_dir: str, seeds: int, total_steps: int, state: dict | None = None, start_time: float | None = None
  ):
    self.run_dir, self.seeds, self.total_steps = run_dir, seeds, total_steps
    state = state or {}
    self.rows = int(state.get("rows", 0))
    self.wall_offset = float(state.get("wall_time_s", 0.0))
    self.acc = state.get("acc") or self._empty_acc()
    self.start = time.time() if start_time is None else start_time
    self.path = os.path.join(run_dir, "metrics.csv")
    self._prepare_csv()
    self._tb = _summary_writer(run_dir)
    self._rate_mark = (time.time(), None)
    self._eta_mark = None

  def _empty_acc(self) -> dict:
    return {"chunks": 0, "learn": [0.0] * self.seeds, "sums": {}, "latest": {}, "eval": None}

  def _prepare_csv(self):
    """Keeps the header plus the first `rows` rows (a resumed run appends after them); atomic."""
    rows = []
    if os.path.exists(self.path) and self.rows:
      with open(self.path, newline="") as f:
        rows = list(csv.DictReader(f))[: self.rows]  # a run from before a new column gets it empty
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=COLUMNS, restval="", extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    write_atomic(self.path, lambda f: f.write(text.getvalue().encode()))

  def wall_time(self) -> float:
    """Seconds since the run started (compile included; resumed runs add the earlier time)."""
    return self.wall_offset + time.time() - self.start

  def state(self) -> dict:
    """JSON-able position for the checkpoint."""
    return {"rows": self.rows, "wall_time_s": self.wall_time(), "acc": self.acc}

  def add_chunk(self, summary: dict) -> None:
    """Accumulates one chunk's per-seed summary ({name: (K,) array})."""
    acc = self.acc
    acc["chunks"] += 1
    learn = np.asarray(summary["learn_steps"], np.float64)
    acc["learn"] = [a + float(b) for a, b in zip(acc["learn"], learn)]
    for name in SUMMED + AVERAGED:
      weight = learn if name in AVERAGED and name != "reward_mean" else np.ones_like(learn)
      value = np.nan_to_num(np.asarray(summary[name], np.float64)) * weight
      old = acc["sums"].get(name, [0.0] * self.seeds)
      acc["sums"][name] = [a + float(b) for a, b in zip(old, value)]
    for name in LATEST:
      acc["latest"][name] = [float(x) for x in np.asarray(summary[name])]

  def add_eval(self, result: dict) -> None:
    """Records an evaluation ({name: (K,) array}) for the next row and prints it."""
    self.acc["eval"] = {k: [float(x) for x in np.asarray(v)] for k, v in result.items()}
    parts = [
      f"seed {k}: return {result['eval_return'][k]:.1f} laps {float(result['eval_laps'][k]):g} "
      f"lap_time {result['eval_lap_time'][k]:.1f}s progress {result['eval_progress'][k]:.0f}m"
      for k in range(self.seeds)
    ]
    print("\r\033[K[eval] " + " | ".join(parts), file=sys.stderr, flush=True)

  def write_rows(self, env_steps: int) -> None:
    """One CSV row per seed for the interval, TensorBoard scalars; resets the accumulator."""
    acc, wall = self.acc, self.wall_time()
    now, (last_t, last_steps) = time.time(), self._rate_mark
    rate = (env_steps - last_steps) * self.seeds / max(now - last_t, 1e-9) if last_steps is not None else math.nan
    self._rate_mark = (now, env_steps)
    rows = []
    for k in range(self.seeds):
      row = dict(seed=k, env_steps=env_steps, wall_time_s=round(wall, 3), steps_per_s=round(rate, 1))
      for name in SUMMED:
        row[name] = acc["sums"].get(name, [0.0] * self.seeds)[k]
      row["reward_mean"] = acc["sums"]["reward_mean"][k] / max(acc["chunks"], 1)
      for name in AVERAGED[1:]:
        learned = acc["learn"][k]
        row[name] = acc["sums"][name][k] / learned if learned > 0 else math.nan
      for name in LATEST:
        row[name] = acc["latest"][name][k]
      for name in COLUMNS:
        if name.startswith("eval_"):
          row[name] = acc["eval"][name][k] if acc["eval"] else ""
      rows.append(row)
    with open(self.path, "a", newline="") as f:
      writer = csv.DictWriter(f, fieldnames=COLUMNS)
      writer.writerows(rows)
    self.rows += len(rows)
    if self._tb is not None:
      for row in rows:
        tag = f"seed{row['seed']}/" if self.seeds > 1 else ""
        for name, value in row.items():
          if name not in ("seed", "env_steps") and value != "" and not _isnan(value):
            self._tb.add_scalar(tag + name, float(value), env_steps)
      self._tb.flush()
    self.acc = self._empty_acc()

  def progress(self, env_steps: int, steps_per_s: float, episode_return, laps) -> None:
    """The live carriage-return line on stderr: `print(self.progress_line(...))`."""
    print(self.progress_line(env_steps, steps_per_s, episode_return, laps), end="", file=sys.stderr, flush=True)

  def progress_line(self, env_steps: int, steps_per_s: float, episode_return, laps, now: float | None = None) -> str:
    """The progress text. env_steps and total_steps count per seed; steps_per_s (the last chunk's,
    shown) counts all seeds together. The ETA comes from the mean rate since the first call, which
    already paid the compilation, so evaluations and a slow chunk do not make it jump."""
    now = time.time() if now is None else now
    if self._eta_mark is None:
      self._eta_mark = (now, env_steps)
    t0, s0 = self._eta_mark
    rate = (env_steps - s0) / (now - t0) if env_steps > s0 and now > t0 else steps_per_s / self.seeds
    eta = (self.total_steps - env_steps) / rate if rate > 0 else math.nan
    seeds = f" ({self.seeds} seeds)" if self.seeds > 1 else ""
    frac = env_steps / max(self.total_steps, 1)
    return (
      f"\r\033[K[{100 * frac:5.1f}%] {env_steps}/{self.total_steps} steps  {steps_per_s:7.0f} steps/s{seeds}  "
      f"ETA {_fmt_time(eta)}  return {_fmt(_mean(episode_return))}  laps {_fmt(_mean(laps))}"
    )

  def close(self) -> None:
    print("", file=sys.stderr, flush=True)
    if self._tb is not None:
      self._tb.close()


def _summary_writer(run_dir: str):
  try:
    from tensorboardX import SummaryWriter
  except ImportError:  # TensorBoard is optional; metrics.csv is always written
    return None
  return SummaryWriter(run_dir)


def _mean(x) -> float:
  x = np.asarray(x, np.float64)
  x = x[np.isfinite(x)]
  return float(x.mean()) if x.size else math.nan


def _isnan(x) -> bool:
  return isinstance(x, float) and math.isnan(x)


def _fmt(x) -> str:
  return "   n/a" if _isnan(float(x)) else f"{float(x):6.1f}"


def _fmt_time(seconds: float) -> str:
  if not math.isfinite(seconds):
    return "--:--"
  m, s = divmod(int(seconds), 60)
  return f"{m // 60}h{m % 60:02d}m" if m >= 60 else f"{m}m{s:02d}s"
