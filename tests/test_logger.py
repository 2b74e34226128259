"""The progress line of mjx_racer.training.logger (host code only, nothing compiled)."""

import re

from mjx_racer.training.logger import Logger


def _eta_seconds(line: str) -> int:
  m = re.search(r"ETA (\d+)m(\d+)s", line)
  return 60 * int(m.group(1)) + int(m.group(2))


def test_eta_counts_steps_per_seed_and_uses_the_mean_rate(tmp_path):
  # 3 seeds, 30,000 env steps each; all seeds together step 300/s, so each seed 100/s.
  logger = Logger(str(tmp_path), seeds=3, total_steps=30_000)
  first = logger.progress_line(1_000, 300.0, [1.0], [0.0], now=100.0)
  assert "(3 seeds)" in first and _eta_seconds(first) == 290  # 29,000 steps of one seed at 100/s
  # 10 s later, 1,000 more steps per seed: still 100/s per seed on average, even though the last
  # chunk (slowed by an evaluation, say) reports 30 steps/s.
  second = logger.progress_line(2_000, 30.0, [1.0], [0.0], now=110.0)
  assert " 30 steps/s (3 seeds)" in second and _eta_seconds(second) == 280
  logger.close()


def test_one_seed_line_has_no_seed_count(tmp_path):
  logger = Logger(str(tmp_path), seeds=1, total_steps=1_000)
  line = logger.progress_line(500, 50.0, [2.0], [1.0], now=0.0)
  assert "seeds" not in line and _eta_seconds(line) == 10 and "[ 50.0%] 500/1000 steps" in line
  logger.close()
