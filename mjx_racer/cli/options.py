"""Command-line options generated from frozen config dataclasses: one flag per field (host code).

    add_field_options(parser, TrainConfig, names, overrides)   # --field-name, help from the docstring

A field `batch_size: int = 16` followed by its docstring string literal becomes
`--batch-size N` of type int, its help the docstring's first sentence; a bool field
becomes a `--name/--no-name` pair. Every flag defaults to None: "keep the preset's value".
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import re
import textwrap
from typing import Dict, Iterable, Mapping

_TYPES = {"int": int, "float": float, "str": str}
_SENTENCE_END = re.compile(r"(?<=[.!?])\s+(?=[A-Z'(])")


@functools.lru_cache(maxsize=None)
def field_docs(cls: type) -> Dict[str, str]:
  """{field name: its docstring} of a dataclass whose fields are each followed by a string literal."""
  tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
  body = tree.body[0].body
  docs = {}
  for node, after in zip(body, body[1:]):
    if (
      isinstance(node, ast.AnnAssign)
      and isinstance(node.target, ast.Name)
      and isinstance(after, ast.Expr)
      and isinstance(after.value, ast.Constant)
      and isinstance(after.value.value, str)
    ):
      docs[node.target.id] = inspect.cleandoc(after.value.value)
  return docs


def first_sentence(doc: str) -> str:
  """The docstring's first sentence, on one line (all of it when it has one sentence)."""
  text = " ".join(doc.split())
  return _SENTENCE_END.split(text, maxsplit=1)[0]


def flag(name: str) -> str:
  """'--batch-size' for the field 'batch_size'."""
  return "--" + name.replace("_", "-")


def field_type(cls: type, name: str) -> str:
  """The field's annotation as written ('int', 'bool', 'tuple | None', ...)."""
  annotation = {f.name: f.type for f in dataclasses.fields(cls)}[name]
  return annotation if isinstance(annotation, str) else getattr(annotation, "__name__", str(annotation))


def add_field_options(
  parser: argparse.ArgumentParser, cls: type, names: Iterable[str], extra: Mapping[str, dict] = {}
) -> None:
  """One option per field in `names` (default None = keep the preset's value).

  Args:
    parser: where the options go.
    cls: the frozen config dataclass the fields belong to.
    names: field names, in the order the options are listed.
    extra: {field: add_argument keywords} for a field whose flag is not inferred from its type
      (metavar, choices, or type=str for text that the caller parses).
  Raises:
    ValueError: a name that is not a field of cls, has no docstring, or whose type has no flag.
  """
  docs = field_docs(cls)
  for name in names:
    if name not in docs:
      raise ValueError(f"{cls.__name__}.{name}: not a field with a docstring")
    kwargs = dict(default=None, help=first_sentence(docs[name]).replace("%", "%%"))
    kind = field_type(cls, name)
    if kind == "bool":
      kwargs["action"] = argparse.BooleanOptionalAction
    elif kind in _TYPES:
      kwargs["type"] = _TYPES[kind]
    elif "type" not in extra.get(name, {}):
      raise ValueError(f"{cls.__name__}.{name}: a {kind!r} field needs its option's type given")
    kwargs.update(extra.get(name, {}))
    parser.add_argument(flag(name), **kwargs)
