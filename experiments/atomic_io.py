"""Whole-or-nothing writes of the command lines' small outputs: text, JSON and figures (reports, comparisons).

The output goes to a temporary file beside PATH first and is renamed over PATH, so a kill mid-write
leaves the previous file (or none), never a truncated one.
"""

from __future__ import annotations

import json
import os
from typing import Any


def write_text_atomic(path: str, text: str) -> None:
  tmp = f'{path}.tmp'
  with open(tmp, 'w') as f:
    f.write(text)
  os.replace(tmp, path)


def write_json_atomic(path: str, obj: Any) -> None:
  write_text_atomic(path, json.dumps(obj, indent=1))


def save_figure_atomic(fig, path: str, dpi: int) -> None:
  """matplotlib `fig` -> PATH through a temporary file of the same extension (the format follows it)."""
  root, ext = os.path.splitext(path)
  tmp = f'{root}.tmp{ext}'
  fig.savefig(tmp, dpi=dpi)
  os.replace(tmp, path)
