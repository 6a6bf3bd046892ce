"""The filmstrip a probe stored in a trial folder (``tatd probe film STORE`` renders it; see
``protocols.probes``): the report reads the frames, it runs no policy."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from protocols.store import FILMSTRIP_FILE


@dataclass(frozen=True)
class Filmstrip:
    """Frames, or why there are none."""

    frames: list[np.ndarray]
    """RGB frames (``H x W x 3``, uint8), evenly spaced over one episode; empty when there are none."""
    note: str
    """What was rendered (trial, task, episode seed), or why there is nothing."""
    steps: list[int] = field(default_factory=list)
    """Episode step of each frame."""


def stored(folder: Path, root: Path) -> Filmstrip:
    """The frames stored in ``folder`` (a trial folder of the store ``root``), or a note saying how to make them."""
    path = folder / FILMSTRIP_FILE
    if not path.is_file():
        return Filmstrip(
            [], f"filmstrip skipped: none stored for {folder.parent.name} {folder.name} (tatd probe film {root})"
        )
    with np.load(path) as data:
        return Filmstrip(list(data["frames"]), str(data["note"]), [int(s) for s in data["steps"]])
