"""Drawing a diagram with Graphviz."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

from pydrake.systems.framework import Diagram

FORMATS = {".svg": "svg", ".png": "png", ".dot": None}


class DrawError(ValueError):
    """A user error while drawing (bad output name, Graphviz missing); one line."""


def draw_diagram(diagram: Diagram, out: Path, max_depth: int = 2) -> Path:
    """Writes ``diagram`` to ``out`` (.svg, .png or .dot) and returns the path."""
    suffix = out.suffix.lower()
    if suffix not in FORMATS:
        raise DrawError(f"{out}: output must end in .svg, .png or .dot")
    dot_source = diagram.GetGraphvizString(max_depth=max_depth)
    out.parent.mkdir(parents=True, exist_ok=True)
    if FORMATS[suffix] is None:
        out.write_text(dot_source)
        return out
    dot = shutil.which("dot")
    if dot is None:
        raise DrawError("graphviz 'dot' not found on PATH (Debian: apt-get install graphviz)")
    result = subprocess.run(
        [dot, f"-T{FORMATS[suffix]}", "-o", str(out)], input=dot_source.encode(),
        capture_output=True, check=False,
    )
    if result.returncode != 0:
        message = result.stderr.decode(errors="replace").strip().splitlines()
        raise DrawError(f"{out}: dot failed: {message[0] if message else result.returncode}")
    return out
