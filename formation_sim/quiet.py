"""Process-wide set-up for the solvers: one home for what every process of the edge does
at its start (the command line, the server it starts, and each sweep worker)."""

from __future__ import annotations

import os
import sys
import warnings

from threadpoolctl import threadpool_limits


def prepare_solvers() -> None:
    """One BLAS thread, the SDPs' cone programs kept on disk, and the solvers quiet.

    The robots' SDPs run on the controller's own threads, and the structured solver's small
    matrix products and eigenvalue calls go to OpenBLAS, which by default starts threads of
    its own for each: they took the cores from each other, and two SDP threads solved no
    faster than one (team50's 10 s: 16.6 s with the structured solver, 7.9 s with one BLAS
    thread; Clarabel's 14.6 and 12.7 s). No matrix here is large enough to want more.

    The cone programs are read from `formation_sim.program_store` (and written there when
    first built), so that a process whose programs are there never imports cvxpy.

    cvxpy warns on every "almost solved" step (the status is logged per solve instead),
    and HiGHS prints a banner on the first model a process makes: make that one here,
    with the standard output closed for a moment."""
    import scipy.linalg  # noqa: F401  (the OpenBLAS numba's kernel calls: loaded, so that the limit reaches it)

    from formation_sim.program_store import ProgramFiles
    from sim import sdp

    threadpool_limits(1, user_api="blas")
    sdp.use_program_store(ProgramFiles())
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
