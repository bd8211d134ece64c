"""The standard drill library: the drill files shipped in the package (drills/library)."""

from __future__ import annotations

from pathlib import Path

from drills._model import Drill
from drills._parse import load_drills


def library_dir() -> Path:
    """The folder of the standard drills, inside the installed package."""
    return Path(__file__).resolve().parent / "library"


def library() -> list[Drill]:
    """Every standard drill, checked; [] while the folder holds none (DrillFileError if any
    file in it cannot run)."""
    folder = library_dir()
    if not any(folder.glob("*.toml")):
        return []
    return load_drills([folder])
