"""NumPy's CPU dispatch capped below AVX-512, so that the synthetic world is the same files on every x86-64
machine with AVX2.

NumPy picks some float64 functions (sin, cos, exp, arctan2, ...) by the CPU it runs on: with AVX-512 it calls
vectorised implementations whose last bits differ from the ones it calls below it, and the world's traffic turns
a last bit into another scene (seed 0 of the default world on an AVX-512 machine: 85 of its 123 val and test
files differ, constant velocity's test L2 is 1.116 instead of 1.109). NumPy reads the cap, an environment
variable, once, when it is imported:

- importing ``dynflowdrive`` sets it when NumPy is not imported yet (the console command, and every script that
  imports the package first);
- otherwise :func:`uncapped` is true and ``generate_dataset`` runs its scenes in worker processes started with
  the cap (:func:`capped_environment`).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping

VARIABLE = "NPY_DISABLE_CPU_FEATURES"
# NumPy 1.26's AVX-512 dispatch targets (numpy.core._multiarray_umath.__cpu_dispatch__); naming one the machine
# lacks is allowed
AVX512_TARGETS = ("AVX512F", "AVX512CD", "AVX512_KNL", "AVX512_KNM", "AVX512_SKX", "AVX512_CLX", "AVX512_CNL",
                  "AVX512_ICL")


def capped_environment(environ: Mapping[str, str]) -> dict[str, str]:
    """``environ`` with the AVX-512 targets added to NumPy's disabled features (the ones already named kept)."""
    named = environ.get(VARIABLE, "").replace(",", " ").split()
    return {**environ, VARIABLE: " ".join([*named, *(f for f in AVX512_TARGETS if f not in named)])}


def cap_before_import() -> None:
    """Cap this process's NumPy (and its children's) unless NumPy is already imported."""
    if "numpy" not in sys.modules:
        os.environ[VARIABLE] = capped_environment(os.environ)[VARIABLE]


def uncapped() -> bool:
    """Whether this process's NumPy dispatches to AVX-512 (it was imported before the cap, on such a CPU)."""
    try:
        from numpy._core import _multiarray_umath as umath  # NumPy 2
    except ImportError:
        from numpy.core import _multiarray_umath as umath
    return any(umath.__cpu_features__.get(name, False) for name in AVX512_TARGETS)
