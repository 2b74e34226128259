"""Tests for the `mjx-racer track show` command: the printed facts, the PNG, and bad input
(one line on stderr, exit status 2, no traceback)."""

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from mjx_racer import cli
from mjx_racer.sim.track import load_track

REPO = Path(__file__).resolve().parent.parent


def run_cli(*args):
  """The real command in a fresh interpreter (what a user sees)."""
  return subprocess.run(
    [sys.executable, "-m", "mjx_racer.cli", *map(str, args)], cwd=REPO, capture_output=True, text=True, timeout=120
  )


def _number_after(label, text):
  m = re.search(rf"{label}\D*([0-9]+(?:\.[0-9]+)?)", text)
  assert m, f"no {label!r} in output:\n{text}"
  return float(m.group(1))


def _check_facts(out, track):
  assert _number_after("length", out) == pytest.approx(track.length, abs=0.06)
  assert _number_after("width", out) == pytest.approx(track.width, abs=0.06)
  assert _number_after("radius", out) == pytest.approx(track.min_radius, abs=0.06)


def _check_png(path):
  with Image.open(path) as img:
    img.load()
    assert img.format == "PNG"
    w, h = img.size
    assert 100 <= min(w, h) and max(w, h) <= 4096, img.size
    pixels = np.asarray(img.convert("RGB"))
  assert pixels.std() > 10, "the preview is nearly blank"


def test_track_show_shipped_name_writes_png(tmp_path):
  out = tmp_path / "preview.png"
  res = run_cli("track", "show", "tiny", "--out", out)
  assert res.returncode == 0, res.stderr
  _check_facts(res.stdout, load_track("tiny"))
  _check_png(out)


def test_track_show_json_path_in_process(tmp_path, capsys):
  data = {
    "name": "ring",
    "width": 8.0,
    "points": [[50 * np.cos(a), 30 * np.sin(a)] for a in np.linspace(0, 2 * np.pi, 48, endpoint=False)],
  }
  path = tmp_path / "ring.json"
  path.write_text(json.dumps(data))
  out = tmp_path / "ring.png"
  assert cli.main(["track", "show", str(path), "--out", str(out)]) == 0
  captured = capsys.readouterr()
  _check_facts(captured.out, load_track(path))
  assert captured.err == ""
  _check_png(out)
  assert cli.main(["track", "show", str(path)]) == 0  # without --out: no file, still the facts
  _check_facts(capsys.readouterr().out, load_track(path))


def _one_line_error(res, *words):
  assert res.returncode == 2, (res.returncode, res.stderr)
  assert "Traceback" not in res.stderr, res.stderr
  lines = res.stderr.strip().splitlines()
  assert len(lines) == 1, f"expected one line on stderr, got:\n{res.stderr}"
  for w in words:
    assert w in lines[0], f"{w!r} not in {lines[0]!r}"


def test_broken_track_file_one_line_exit_2(tmp_path):
  bad = tmp_path / "bad.json"
  bad.write_text('{"name": "x", "width": "wide", "points": []}')
  _one_line_error(run_cli("track", "show", bad, "--out", tmp_path / "x.png"), str(bad), "'width'")
  assert not (tmp_path / "x.png").exists()


def test_unwritable_preview_path_one_line_exit_2(tmp_path):
  _one_line_error(run_cli("track", "show", "tiny", "--out", tmp_path / "no_such_dir" / "x.png"), "no_such_dir")


BAD_TEXT = {
  "not_json": ("{nope", "JSON"),
  "empty": ("", "empty"),
  "list": ("[1, 2]", "object"),
  "missing_points": ('{"name": "x", "width": 10}', "'points'"),
  "nan_coordinate": ('{"name": "x", "width": 10, "points": [[0, 0], [NaN, 1], [2, 2], [3, 0]]}', "'points[1]'"),
  "figure_eight": (
    json.dumps(
      {
        "name": "8",
        "width": 4,
        "points": [[100 * np.sin(t), 50 * np.sin(2 * t)] for t in np.linspace(0, 2 * np.pi, 40, endpoint=False)],
      }
    ),
    "self-intersecting",
  ),
}


@pytest.mark.parametrize("case", sorted(BAD_TEXT))
def test_bad_input_in_process_one_line_exit_2(case, tmp_path, capsys):
  text, words = BAD_TEXT[case]
  path = tmp_path / f"{case}.json"
  path.write_text(text)
  assert cli.main(["track", "show", str(path)]) == 2
  err = capsys.readouterr().err
  assert len(err.strip().splitlines()) == 1 and str(path) in err and words in err, err


@pytest.mark.parametrize("argv", [["track", "show"], ["track"], ["track", "show", "tiny", "--bogus"], ["nope"]])
def test_bad_command_line_one_line_exit_2(argv, capsys):
  with pytest.raises(SystemExit) as e:
    cli.main(argv)
  assert e.value.code == 2
  assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_unknown_track_name(capsys):
  assert cli.main(["track", "show", "no_such_track"]) == 2
  err = capsys.readouterr().err
  assert len(err.strip().splitlines()) == 1 and "no_such_track" in err and "tiny" in err, err


def test_asynchronous_training_is_recognised_before_jax_starts(tmp_path):
  """`train` that runs asynchronously gets one XLA host device per core (cli._one_device_per_core)."""
  run = tmp_path / "run"
  run.mkdir()
  (run / "config.json").write_text(json.dumps({"asynchronous": True}))
  (tmp_path / "sync").mkdir()
  (tmp_path / "sync" / "config.json").write_text(json.dumps({"asynchronous": False}))
  asynchronous = lambda *argv: cli._asynchronous_training(cli.build_parser().parse_args(list(argv)))
  assert asynchronous("train", "--config", "smoke", "--asynchronous")
  assert asynchronous("train", "--resume", str(run))
  assert asynchronous("train", f"--resume={run}", "--steps", "10")
  assert not asynchronous("train", "--resume", str(tmp_path / "sync"))
  assert not asynchronous("train", "--resume", str(tmp_path / "missing"))
  assert not asynchronous("train", "--config", "smoke")
  assert not asynchronous("train", "--asynchronous", "--no-asynchronous")  # the last flag wins
  assert asynchronous("train", "--no-asynchronous", "--asynchronous")
  assert not asynchronous("eval", str(run))
