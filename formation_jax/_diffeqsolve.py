"""`diffrax.diffeqsolve` as the package calls it: the same solve, traced into a smaller
program.

Before its loop, diffrax computes the threshold at which a step end is rounded to t1,
`t1` moved 100 floating-point numbers down, as 100 chained `equinox.internal.prevbefore`
calls. Each lowers to ~24 scalar HLO operations (integer bit arithmetic and selects), so
every solve program carries a chain of ~2,400 operations: 60 % of the operations of
`propagate`'s program at 4 followers. `diffeqsolve` below traces diffrax's loop with
the same 100 results read from one `lax.scan` of equinox's `prevbefore` (`_Internal`):
the same values, a few operations in the program. Measured (benchmarks/bench_compile.py,
benchmarks/README.md), `propagate`'s program traced and compiled in 0.78x the time at 4
followers and 0.76x at 4,096, `stm`'s in 0.91x.
"""

import diffrax
import diffrax._integrate
import equinox.internal as eqxi
import jax

__all__ = ["diffeqsolve"]


# How many of the chain's results one loop computes at a time (diffrax asks for 100).
_BLOCK = 128


def _chain_of_equinox(x, length=_BLOCK):
    """`(length, *x.shape)`: `x` moved 1, 2, ..., `length` floating-point numbers down
    by equinox's own `prevbefore`, in one loop of that length."""
    def step(y, _):
        y = eqxi.prevbefore(y)
        return y, y

    return jax.lax.scan(step, x, length=length)[1]


class _Internal:
    """equinox.internal as diffrax's loop sees it during `diffeqsolve`. Its
    `prevbefore`, called in a chain (each call on the last one's result, as diffrax's
    loop does), reads each result from one loop of equinox's `prevbefore` started at
    the chain's first input: the program keeps that loop (a few operations, run 128
    times) instead of 100 copies of the operations, and the values are equinox's own.
    A call on anything else starts a new chain."""

    def __init__(self):
        self._last = self._results = None
        self._count = 0

    def prevbefore(self, x):
        if self._last is None or x is not self._last:
            self._count = 0
        if self._count % _BLOCK == 0:  # x: the chain's input, or the last block's end
            self._results = _chain_of_equinox(x)
        self._last = self._results[self._count % _BLOCK]
        self._count += 1
        return self._last

    def __getattr__(self, name):
        return getattr(eqxi, name)


def diffeqsolve(*args, **kwargs):
    """`diffrax.diffeqsolve(*args, **kwargs)`, with diffrax's step-end threshold traced
    as one loop instead of ~2,400 operations (module docstring). While this call traces,
    diffrax's integration module sees `_Internal` as its `equinox.internal`; it is put
    back after. The values are the same bit for bit, so a solve another thread traces
    meanwhile is unaffected whichever it sees. A diffrax without that module attribute
    (another version) is called as it is."""
    module = diffrax._integrate
    if getattr(module, "eqxi", None) is not eqxi:
        return diffrax.diffeqsolve(*args, **kwargs)
    module.eqxi = _Internal()
    try:
        return diffrax.diffeqsolve(*args, **kwargs)
    finally:
        module.eqxi = eqxi
