"""Compiled inner loops of the HMM (numba), with the numpy loops as the fallback.

The Viterbi recursion and the forward and backward passes are sequential over the
steps, and with at most 16 states a step is a few hundred flops: in numpy each step is
bound by the cost of its half-dozen calls (≈ 10 µs), in a compiled loop by the flops
(≈ 0.3 µs). ``viterbi_loop`` and ``forward_loop`` / ``backward_loop`` do exactly what the
numpy loops in :mod:`mapfeat.match.hmm` do, in the same order (first maximum wins a
tie), so the states are the same; sums are taken in index order, so posteriors can
differ from numpy's matrix products in the last bits.

Loading them costs ≈ 1.5 s once per process (importing numba, reading the compiled
code from ``__pycache__``; the first compile, once per installation, ≈ 4 s), which a
short trace would not earn back (numpy: ≈ 27 µs a step). So :func:`compiled` gives them
for HMMs of at least ``MIN_STEPS`` steps only, loading them on the first. The choice
depends on the HMM alone, never on what the process matched before: a drive's output is
the same bits in any worker (the two differ in the last bits of ``prob``). Where numba
cannot be imported, :mod:`~mapfeat.match.hmm` runs its numpy loops at every size.
"""

from __future__ import annotations

import functools
import types

import numpy as np

__all__ = ["MIN_STEPS", "compiled", "contiguous", "load"]

#: Steps of the first HMM that is worth loading the compiled loops for (≈ 0.05 s of numpy).
MIN_STEPS = 2000


def _viterbi_loop(emit, trans, state, starts):
    """Viterbi with breaks: fills ``state`` and ``starts`` (a segment starts there)."""
    n, k = emit.shape
    back = np.zeros((n, k), dtype=np.int64)
    ends = np.zeros((n, 2), dtype=np.int64)
    delta = emit[0].copy()
    best = np.empty(k)
    nb = np.empty(k, dtype=np.int64)
    m = 0
    for t in range(n - 1):
        alive = False
        for j in range(k):
            bi = 0
            bv = delta[0] + np.float64(trans[t, 0, j])
            for i in range(1, k):
                v = delta[i] + np.float64(trans[t, i, j])
                if v > bv:
                    bv = v
                    bi = i
            nb[j] = bi
            best[j] = bv + emit[t + 1, j]
            if best[j] > -np.inf:
                alive = True
        if not alive:
            ends[m, 0] = t
            ends[m, 1] = np.argmax(delta)
            m += 1
            starts[t + 1] = True
            for j in range(k):
                delta[j] = emit[t + 1, j]
        else:
            for j in range(k):
                back[t + 1, j] = nb[j]
                delta[j] = best[j]
    ends[m, 0] = n - 1
    ends[m, 1] = np.argmax(delta)
    # backtrack each segment from its end
    for e in range(m + 1):
        t = ends[e, 0]
        state[t] = ends[e, 1]
        while not starts[t]:
            state[t - 1] = back[t, state[t]]
            t -= 1


def _forward_loop(tr, em, starts, alpha, t0):
    """Scaled forward pass from step ``t0`` (``alpha[t0 - 1]`` known); returns the first
    step whose message underflowed (the caller takes it in log space), or ``n``."""
    n, k = alpha.shape
    a = np.empty(k)
    for t in range(t0, n):
        if starts[t]:
            z = 0.0
            for j in range(k):
                z += em[t, j]
            for j in range(k):
                alpha[t, j] = em[t, j] / z
            continue
        z = 0.0
        for j in range(k):
            s = 0.0
            for i in range(k):
                s += alpha[t - 1, i] * np.float64(tr[t - 1, i, j])
            a[j] = s
            z += s
        if not z > 0:
            return t
        for j in range(k):
            alpha[t, j] = a[j] / z
    return n


def _backward_loop(tr, starts, beta, t0):
    """Scaled backward pass from step ``t0`` down (``beta[t0 + 1]`` known); returns the
    first step whose message underflowed, or -1."""
    n, k = beta.shape
    b = np.empty(k)
    for t in range(t0, -1, -1):
        if starts[t + 1]:
            for j in range(k):
                beta[t, j] = 1.0
            continue
        z = 0.0
        for i in range(k):
            s = 0.0
            for j in range(k):
                s += np.float64(tr[t, i, j]) * beta[t + 1, j]
            b[i] = s
            z += s
        if not z > 0:
            return t
        for i in range(k):
            beta[t, i] = b[i] / z
    return -1


#: The types the loops are compiled for, eagerly at load, so that no compile ever lands
#: in the middle of a match (:func:`contiguous` gives the arrays these types).
_SIGS = {
    "viterbi": "void(f8[:, ::1], f8[:, :, ::1], i8[::1], b1[::1])",
    "forward": "i8(f8[:, :, ::1], f8[:, ::1], b1[::1], f8[:, ::1], i8)",
    "backward": "i8(f8[:, :, ::1], b1[::1], f8[:, ::1], i8)",
}


@functools.cache
def load() -> types.SimpleNamespace | None:
    """The compiled loops (``viterbi_loop``, ``forward_loop``, ``backward_loop``), or
    ``None`` where numba cannot be imported. Loaded once per process."""
    try:
        from numba import njit
    except Exception:  # numba is a dependency; without it the numpy loops still work
        return None

    def jit(name, fn, cache):
        # cache=True: compiled once per installation (into __pycache__), not per process
        return njit([_SIGS[name]], cache=cache, nogil=True)(fn)

    # no writable cache location (a read-only install without a home): compile in
    # memory; a compiler that fails: the numpy loops
    for cache in (True, False):
        try:
            return types.SimpleNamespace(
                viterbi_loop=jit("viterbi", _viterbi_loop, cache),
                forward_loop=jit("forward", _forward_loop, cache),
                backward_loop=jit("backward", _backward_loop, cache),
            )
        except Exception:
            continue
    return None


def contiguous(a: np.ndarray) -> np.ndarray:
    """``a`` as a C-contiguous float64 array, the compiled loops' type (a float32
    transition array is widened exactly: the loops compute in float64 either way)."""
    return np.ascontiguousarray(a, dtype=np.float64)


def compiled(n_steps: int) -> types.SimpleNamespace | None:
    """The compiled loops for an HMM of ``n_steps`` steps: for ``MIN_STEPS`` or more
    (``None`` below, or without numba: the numpy loops)."""
    return load() if n_steps >= MIN_STEPS else None
