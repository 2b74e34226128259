"""Links a wheel's dependencies from an existing environment into a fresh venv (.ci/wheel_test.sh).

    python .ci/link_deps.py WHEEL EXTRAS FROM_SITE_PACKAGES TO_SITE_PACKAGES

Walks the wheel's Requires-Dist (with the comma-separated EXTRAS) and, recursively, those of the
distributions it needs, as installed in FROM_SITE_PACKAGES (the clone's .venv, which `make test`
has just installed from the same pyproject.toml), and hard-links (else copies) the files of those
distributions alone into TO_SITE_PACKAGES: a package the wheel imports but does not declare stays
missing, as in a venv that pip filled. Files outside site-packages (the dependencies' console
scripts) are left out. Exits 1 with the reason when a requirement is missing or its installed
version does not satisfy it; the wheel test then has pip install the dependencies instead.
"""

import os
import re
import shutil
import sys
import zipfile
from importlib import metadata

from pip._vendor.packaging.requirements import Requirement
from pip._vendor.packaging.utils import canonicalize_name


def wheel_requirements(wheel: str) -> list:
  with zipfile.ZipFile(wheel) as z:
    name = next(n for n in z.namelist() if re.fullmatch(r"[^/]+\.dist-info/METADATA", n))
    text = z.read(name).decode()
  return [line.split(":", 1)[1].strip() for line in text.splitlines() if line.startswith("Requires-Dist:")]


def wanted(requirement: Requirement, extras: set) -> bool:
  """Whether the requirement applies here when its parent is installed with `extras` ('' the base)."""
  return requirement.marker is None or any(requirement.marker.evaluate({"extra": e}) for e in extras)


def closure(requirements: list, extras: set, source: str) -> list:
  """The installed distributions that `requirements` (with `extras`) need, transitively."""
  installed = {canonicalize_name(d.metadata["Name"]): d for d in metadata.distributions(path=[source])}
  found, expanded = {}, set()
  todo = [(Requirement(r), {""} | extras) for r in requirements]
  while todo:
    req, parent_extras = todo.pop()
    if not wanted(req, parent_extras):
      continue
    name = canonicalize_name(req.name)
    dist = installed.get(name)
    if dist is None:
      sys.exit(f"link_deps: {req} is not installed in {source}")
    if not req.specifier.contains(dist.version, prereleases=True):
      sys.exit(f"link_deps: {req} is not satisfied by {name} {dist.version} in {source}")
    found[name] = dist
    for extra in {""} | set(req.extras):
      if (name, extra) not in expanded:
        expanded.add((name, extra))
        todo += [(Requirement(r), {extra}) for r in dist.requires or []]
  return list(found.values())


def link(dists: list, source: str, target: str) -> int:
  done = set()  # a file two distributions list (mujoco-mjx lists mujoco/__init__.py) is linked once
  source = os.path.realpath(source)
  for dist in dists:
    if dist.files is None:
      sys.exit(f"link_deps: {dist.metadata['Name']} has no RECORD in {source}")
    for rel in dist.files:
      src = os.path.realpath(dist.locate_file(rel))
      if src in done or not src.startswith(source + os.sep) or not os.path.isfile(src):
        continue
      done.add(src)
      dst = os.path.join(target, os.path.relpath(src, source))
      os.makedirs(os.path.dirname(dst), exist_ok=True)
      try:
        os.link(src, dst)
      except OSError:
        shutil.copy2(src, dst)
  return len(done)


def main(argv: list) -> int:
  wheel, extras, source, target = argv
  dists = closure(wheel_requirements(wheel), set(filter(None, extras.split(","))), source)
  files = link(dists, source, target)
  names = sorted(f"{d.metadata['Name']}=={d.version}" for d in dists)
  print(f"linked {files} files of {len(names)} distributions: {' '.join(names)}")
  return 0


if __name__ == "__main__":
  sys.exit(main(sys.argv[1:]))
