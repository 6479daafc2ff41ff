"""How the numba kernels are compiled.

FASTMATH: the LLVM fast-math flags of every kernel. Reassociation lets sums over time
vectorise and FMA contraction is allowed; no nnan/ninf (infinity is a sentinel) and exact
division.

NoAliasCompiler: numba's default nopython pipeline with the function's pointer arguments
marked noalias (C's `restrict`), for `@njit(pipeline_class=NoAliasCompiler)`. A loop that
writes several arrays otherwise needs runtime overlap checks between every pair of them;
LLVM gives those up past a few arrays and leaves the loop scalar. Contract: such a function
is never called with two array arguments that share memory where one of them is written.
"""

from __future__ import annotations

from numba.core.compiler import Compiler

FASTMATH = {"nsz", "contract", "reassoc"}


class NoAliasCompiler(Compiler):
    def define_pipelines(self):
        self.state.flags.noalias = True
        return super().define_pipelines()
