"""The robots' SDP cone programs kept on disk between processes (`sim.sdp.ProgramStore`).

Building a vertex count's program from cvxpy takes 0.1-0.3 s and importing cvxpy 0.5-0.9 s
of every process's start, more than a tenth of Example 1's whole run from the shell. The
program depends only on B1, B2, the vertex count, the model's code and cvxpy's version, so
it is kept beside numba's cache of the structured solver (the same writable place:
NUMBA_CACHE_DIR when set, else `sim/__pycache__`), one `.npz` file per program, named by
all of those. A file that is missing, unreadable or not a program is built again and
written over (and that program's files of older models removed); a place that cannot be
written only costs the build, in each process. `formation-sim warm` builds the bundled
scenarios' programs.
"""

from __future__ import annotations

import hashlib
import io
import os
import zipfile
from collections.abc import Mapping
from importlib import metadata
from pathlib import Path

import numpy as np

import sim
from formation_sim.files import write_atomic
from sim import sdp


def cache_dir() -> Path:
    """Where numba keeps the structured solver's cache, and this store its programs."""
    return Path(os.environ.get("NUMBA_CACHE_DIR") or Path(sim.__file__).parent / "__pycache__")


def model_fingerprint() -> str:
    """What else a program depends on: the model's code (sim/sdp.py) and cvxpy's version."""
    digest = hashlib.sha256(Path(sdp.__file__).read_bytes())
    digest.update(metadata.version("cvxpy").encode())
    return digest.hexdigest()[:16]


class ProgramFiles:
    """A `sim.sdp.ProgramStore` of `.npz` files in one directory."""

    def __init__(self, directory: Path | None = None) -> None:
        self.directory = cache_dir() if directory is None else directory
        self._fingerprint = model_fingerprint()

    def path(self, key: str) -> Path:
        return self.directory / f"sdp-program-{key}-{self._fingerprint}.npz"

    def load(self, key: str) -> Mapping[str, np.ndarray] | None:
        try:
            with np.load(self.path(key), allow_pickle=False) as found:
                return {name: found[name] for name in found.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile):
            return None

    def save(self, key: str, arrays: Mapping[str, np.ndarray]) -> None:
        # Written whole (`write_atomic`): processes starting together (a sweep's workers)
        # each read either no file or a complete one. Not compressed: read at every start.
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            write_atomic(self.path(key), buffer.getvalue())
            for stale in self.directory.glob(f"sdp-program-{key}-*.npz"):  # of older models
                if stale != self.path(key):
                    stale.unlink(missing_ok=True)
        except OSError:
            pass  # a place that cannot be written: each process builds its own
