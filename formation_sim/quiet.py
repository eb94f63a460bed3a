"""Process-wide quiet for the solvers: one home for what every process of the edge does
at its start (the command line, and each sweep worker)."""

from __future__ import annotations

import os
import sys
import warnings


def quiet_solvers() -> None:
    """cvxpy warns on every "almost solved" step (the status is logged per solve instead),
    and HiGHS prints a banner on the first model a process makes: make that one here,
    with the standard output closed for a moment."""
    warnings.filterwarnings("ignore", message="Solution may be inaccurate")
    try:
        import highspy
    except ImportError:  # pragma: no cover - installed with cvxpy's HiGHS support
        return
    sys.stdout.flush()
    saved, devnull = os.dup(1), os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        highspy.Highs()
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)
