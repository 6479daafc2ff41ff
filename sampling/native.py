"""Build a small C source into a shared library with the system C compiler and load it.

Used for the fused paper-mode kernel (sampling/adam_kernel.py). Each process compiles once
(about a second) into its own temporary folder, with -march=native: no cache can then be
loaded on a machine it was not built for. When no compiler is found or the build fails,
`load` returns a Built with lib=None and logs one warning line; callers then take their
eager torch path.
"""

from __future__ import annotations

import atexit
import ctypes
import logging
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

COMPILE_TIMEOUT_S = 120
# -fno-math-errno lets sqrt vectorise and -fassociative-math lets sums over time vectorise
# (it changes their rounding only); no -ffast-math: NaN and inf keep their IEEE meaning.
FLAGS = (
    "-O3",
    "-march=native",
    "-fno-math-errno",
    "-fassociative-math",
    "-fno-signed-zeros",
    "-fno-trapping-math",
    "-shared",
    "-fPIC",
    "-std=c11",
)


@dataclass
class Built:
    """A loaded library (None when the build failed), with how long the build took."""

    lib: ctypes.CDLL | None
    seconds: float
    error: str | None = None


_BUILT: dict[str, Built] = {}
log = logging.getLogger(__name__)


def compiler() -> str | None:
    """The C compiler: $CC if set, else the first of cc, gcc, clang on PATH."""
    names = [os.environ["CC"]] if os.environ.get("CC") else ["cc", "gcc", "clang"]
    for name in names:
        path = shutil.which(name)
        if path:
            return path
    return None


def load(name: str, source: str, rebuild: bool = False) -> Built:
    """Compile `source` (once per process and name, unless rebuild) and load it with ctypes."""
    if name in _BUILT and not rebuild:
        return _BUILT[name]
    start = time.perf_counter()
    try:
        lib, error = _build(name, source), None
    except (OSError, subprocess.SubprocessError, RuntimeError) as err:
        lib, error = None, str(err).strip() or repr(err)
        log.warning("native kernel %r unavailable (%s); using the eager torch path", name, error)
    _BUILT[name] = Built(lib, time.perf_counter() - start, error)
    return _BUILT[name]


def _build(name: str, source: str) -> ctypes.CDLL:
    cc = compiler()
    if cc is None:
        raise RuntimeError("no C compiler found (set CC or install gcc)")
    folder = Path(tempfile.mkdtemp(prefix=f"mbrm-{name}-"))
    atexit.register(shutil.rmtree, folder, True)
    src, lib = folder / f"{name}.c", folder / f"{name}.so"
    src.write_text(source)
    done = subprocess.run(
        [cc, *FLAGS, str(src), "-o", str(lib), "-lm"],
        capture_output=True,
        text=True,
        timeout=COMPILE_TIMEOUT_S,
    )
    if done.returncode != 0:
        lines = done.stderr.strip().splitlines()
        first = next((line for line in lines if "error" in line), lines[0] if lines else "")
        raise RuntimeError(f"{Path(cc).name} exited {done.returncode}: {first.strip()}")
    return ctypes.CDLL(str(lib))
