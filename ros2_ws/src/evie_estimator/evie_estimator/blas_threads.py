"""One BLAS thread for the estimator's command-line tools, set before numpy loads.

``identify`` is many small linear-algebra problems (Gram matrices of a few dozen columns,
30-state Riccati equations, observer runs): OpenBLAS's threads add their start-up and
synchronisation to each, and on a shared machine they oversubscribe the cores (measured on
this 2-core machine, issue 32: identify on the shipped 360 s excitation took 30.4 s with
the library's default threads, 17.8 s with one). The variables act when the BLAS library
loads, so ``limit_blas_threads`` must run before numpy is first imported (the console
entries call it first); a value the user set is kept.
"""

from __future__ import annotations

import os
import sys

__all__ = ["BLAS_THREAD_VARIABLES", "limit_blas_threads"]

#: The variables the BLAS builds numpy and scipy load read (OpenBLAS, OpenMP, MKL).
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def limit_blas_threads() -> bool:
    """Ask for one BLAS thread unless the user chose otherwise; True when it can still act
    (numpy not yet imported in this process)."""
    for name in BLAS_THREAD_VARIABLES:
        os.environ.setdefault(name, "1")
    return "numpy" not in sys.modules
