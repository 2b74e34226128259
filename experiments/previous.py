"""The verdicts of an earlier pass over the experiments, for the report's comparison column.

An earlier pass's folders leave results/ when a new pass replaces them (git keeps them); its
verdicts stay in experiments/previous_pass.json, which this module writes from the folders'
experiment JSON files and the report reads:

    python -m experiments.previous results/full-3seed-ddpg=f5b7ea1 results/full-3seed-naf=87edfae

A claim of the new pass is matched to the earlier one by its text. The earlier passes judged a
claim by the difference of means ('holds': True, 'does NOT hold': False, None: not measured);
their verdicts are shown in their own words, so they are not mistaken for interval verdicts.
"""

from __future__ import annotations

import glob
import json
import os
import sys
from typing import Dict, Optional, Sequence

PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "previous_pass.json")
"""Where the earlier pass's verdicts are kept."""
WORDS = {True: "held", False: "did not hold", None: "not measured"}
"""An earlier verdict ('holds' of the older claim format, or a newer 'verdict') in the report's words."""


def _word(claim: dict) -> str:
  if "verdict" in claim:
    return claim["verdict"] or WORDS[None]
  if claim.get("holds") not in WORDS:
    raise ValueError(f"claim {claim.get('claim')!r}: 'holds' must be true, false or null, got {claim.get('holds')!r}")
  return WORDS[claim["holds"]]


def extract(folders: Dict[str, str]) -> dict:
  """{'passes': [{'folder', 'commit'}], 'verdicts': {claim text: word}} from the NN_*.json files of
  each pass folder ({folder: commit}).

  Raises:
    ValueError: a folder without experiment JSON files, or one claim judged twice.
  """
  verdicts, passes = {}, []
  for folder, commit in folders.items():
    files = sorted(glob.glob(os.path.join(folder, "[0-9][0-9]_*.json")))
    if not files:
      raise ValueError(f"{folder}: no experiment JSON files (NN_name.json)")
    passes.append({"folder": folder, "commit": commit})
    for path in files:
      with open(path) as f:
        for c in json.load(f).get("claims", []):
          if c["claim"] in verdicts:
            raise ValueError(f"claim {c['claim']!r} appears twice (again in {path})")
          verdicts[c["claim"]] = _word(c)
  return {"passes": passes, "verdicts": verdicts}


def load(path: str = PATH) -> Optional[dict]:
  """The kept verdicts, or None when there are none."""
  if not os.path.isfile(path):
    return None
  with open(path) as f:
    return json.load(f)


def label(previous: dict) -> str:
  """The column header: the earlier passes' folders and commits."""
  return (
    "earlier pass (" + ", ".join(f"{os.path.basename(p['folder'])} at {p['commit']}" for p in previous["passes"]) + ")"
  )


def main(argv: Sequence[str] = None) -> int:
  args = sys.argv[1:] if argv is None else list(argv)
  if not args or any("=" not in a for a in args):
    raise SystemExit("usage: python -m experiments.previous FOLDER=COMMIT [FOLDER=COMMIT ...]")
  try:
    kept = extract(dict(a.split("=", 1) for a in args))
  except ValueError as e:
    raise SystemExit(f"previous: {e}")
  with open(PATH, "w") as f:
    json.dump(kept, f, indent=1, sort_keys=True)
    f.write("\n")
  print(f"wrote {PATH}: {len(kept['verdicts'])} claims of {len(kept['passes'])} pass(es)")
  return 0


if __name__ == "__main__":
  sys.exit(main())
