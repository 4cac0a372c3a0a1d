"""Viterbi decoding and forward–backward posteriors on padded candidate arrays.

The HMM has ``n`` steps with at most ``K`` states each. Emissions are ``emit[n, K]``
(log, ``-inf`` for padding) and transitions ``trans[n-1, K, K]`` (log, ``-inf`` for an
impossible move). A step whose every transition is impossible starts a new segment: the
chain restarts from the emissions there, so nothing after a break is dropped.
"""

from __future__ import annotations

import numpy as np

from mapfeat.match import _kernels

__all__ = ["viterbi", "posteriors", "posterior_matrix"]


def viterbi(emit: np.ndarray, trans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Most likely state sequence, with breaks where no transition is possible.

    Parameters
    ----------
    emit
        Log emission scores, shape ``(n, K)``; ``-inf`` pads missing candidates. Every
        step must have at least one finite entry.
    trans
        Log transition scores, shape ``(n - 1, K, K)``; ``trans[t, i, j]`` is the move
        from state ``i`` at step ``t`` to state ``j`` at step ``t + 1``.

    Returns
    -------
    state : numpy.ndarray
        int64 ``(n,)``: the chosen state index per step.
    segment : numpy.ndarray
        int32 ``(n,)``: segment number per step, starting at 0, +1 at each break.
    """
    n, k = emit.shape
    state = np.zeros(n, dtype=np.int64)
    segment = np.zeros(n, dtype=np.int32)
    if n == 0:
        return state, segment
    starts = np.zeros(n, dtype=bool)
    starts[0] = True
    kern = _kernels.exact(n)  # the same states as the numpy loop below
    if kern is not None:
        c = _kernels.contiguous
        kern.viterbi_loop(c(emit), c(trans), state, starts)
        return state, (np.cumsum(starts) - 1).astype(np.int32)
    back = np.zeros((n, k), dtype=np.int64)
    cols = np.arange(k)
    delta = emit[0].copy()
    ends = []
    # the loop is per-call overhead bound (K <= 16): ufunc reductions called directly,
    # not through the ndarray method wrappers
    vmax = np.maximum.reduce
    for t in range(n - 1):
        s = delta[:, None] + trans[t]
        b = s.argmax(axis=0)
        best = s[b, cols] + emit[t + 1]
        if vmax(best) == -np.inf:
            # break: close the current segment at t, restart from emissions at t+1
            ends.append((t, int(delta.argmax())))
            starts[t + 1] = True
            delta = emit[t + 1].copy()
        else:
            back[t + 1] = b
            delta = best
    ends.append((n - 1, int(delta.argmax())))
    # backtrack each segment from its end
    for end, last in ends:
        state[end] = last
        t = end
        while not starts[t]:
            state[t - 1] = back[t, state[t]]
            t -= 1
    segment = (np.cumsum(starts) - 1).astype(np.int32)
    return state, segment


def posteriors(
    emit: np.ndarray, trans: np.ndarray, segment: np.ndarray, state: np.ndarray
) -> np.ndarray:
    """Forward–backward posterior probability of the chosen state at each step.

    Parameters
    ----------
    emit, trans, segment
        As for :func:`posterior_matrix`.
    state
        Chosen state per step.

    Returns
    -------
    numpy.ndarray
        float64 ``(n,)`` posterior of ``state`` at each step, in [0, 1].
    """
    post = posterior_matrix(emit, trans, segment)
    return post[np.arange(len(post)), np.asarray(state, dtype=np.int64)]


def posterior_matrix(emit: np.ndarray, trans: np.ndarray, segment: np.ndarray) -> np.ndarray:
    """Forward–backward posterior probability of every state at each step.

    Runs in scaled linear space (each step's scores shifted by their maximum before
    exponentiation, the next step's emission folded into each transition, each message
    renormalised), falling back to log space on a step whose scaled message underflows,
    or whose forward and backward messages have no overlap left.

    Parameters
    ----------
    emit, trans
        As for :func:`viterbi`.
    segment
        Segment number per step, from :func:`viterbi`; messages do not cross breaks.

    Returns
    -------
    numpy.ndarray
        float64 ``(n, K)``: each row sums to 1 over the step's states (0 on padding).
    """
    n, k = emit.shape
    if n == 0:
        return np.zeros((0, k))
    em = np.exp(emit - emit.max(axis=1, keepdims=True))
    if n > 1:
        tmax = trans.max(axis=(1, 2), keepdims=True)
        tmax[~np.isfinite(tmax)] = 0.0
        tr = np.exp(trans - tmax)
        # fold the next step's emission into each transition, once for all steps, so
        # that each step of the two passes below is one matrix-vector product
        tr *= em[1:, None, :]
    else:
        tr = np.zeros((0, k, k))
    new_seg = np.empty(n, dtype=bool)
    new_seg[0] = True
    new_seg[1:] = segment[1:] != segment[:-1]
    alpha = np.empty((n, k))
    a = em[0] / em[0].sum()
    alpha[0] = a
    beta = np.empty((n, k))
    beta[n - 1] = 1.0
    kern = _kernels.compiled(n)
    if kern is not None:
        tr, em = _kernels.contiguous(tr), _kernels.contiguous(em)
        # the compiled passes stop at a step whose scaled message underflowed: that
        # step in log space here, then on
        t = kern.forward_loop(tr, em, new_seg, alpha, 1)
        while t < n:
            alpha[t] = _log_forward(_log(alpha[t - 1]), trans[t - 1], emit[t])
            t = kern.forward_loop(tr, em, new_seg, alpha, t + 1)
        t = kern.backward_loop(tr, new_seg, beta, n - 2)
        while t >= 0:
            beta[t] = _log_backward(_log(beta[t + 1]), trans[t], emit[t + 1])
            t = kern.backward_loop(tr, new_seg, beta, t - 1)
        return _posterior(alpha, beta, trans, emit, new_seg)
    vsum = np.add.reduce  # as in viterbi: the loops are per-call overhead bound
    starts = new_seg.tolist()
    for t in range(1, n):
        if starts[t]:
            a = em[t] / em[t].sum()
        else:
            a = a @ tr[t - 1]
            z = vsum(a)
            if not z > 0:
                a = _log_forward(_log(alpha[t - 1]), trans[t - 1], emit[t])
            else:
                a /= z
        alpha[t] = a
    b = np.ones(k)
    for t in range(n - 2, -1, -1):
        if starts[t + 1]:
            b = np.ones(k)
        else:
            nb = tr[t] @ b
            z = vsum(nb)
            if not z > 0:
                nb = _log_backward(_log(b), trans[t], emit[t + 1])
            else:
                nb /= z
            b = nb
        beta[t] = b
    return _posterior(alpha, beta, trans, emit, new_seg)


def _posterior(alpha, beta, trans, emit, new_seg) -> np.ndarray:
    n = len(alpha)
    p = alpha * beta
    z = p.sum(axis=1, keepdims=True)
    ok = z[:, 0] > 0
    post = np.where(ok[:, None], p / np.where(ok[:, None], z, 1.0), 0.0)
    # Where alpha has its mass only on states whose scaled backward message underflowed
    # (a move that costs hundreds of nats, from the only state possible), the product
    # is 0: take that step's posterior in log space from the next step's message.
    for t in np.flatnonzero(~ok).tolist():
        if t + 1 < n and not new_seg[t + 1]:
            with np.errstate(divide="ignore"):
                lb = _lse(trans[t] + (emit[t + 1] + _log(beta[t + 1]))[None, :], axis=1)
            post[t] = _normalise_log(_log(alpha[t]) + lb)
    return np.clip(post, 0.0, 1.0)


def _log(p: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):
        return np.log(p)


def _lse(x: np.ndarray, axis: int) -> np.ndarray:
    m = x.max(axis=axis)
    m_safe = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        return np.log(np.exp(x - np.expand_dims(m_safe, axis)).sum(axis=axis)) + m_safe


def _normalise_log(la: np.ndarray) -> np.ndarray:
    m = la.max()
    if not np.isfinite(m):
        return np.full(la.shape, 1.0 / la.size)
    p = np.exp(la - m)
    return p / p.sum()


def _log_forward(la: np.ndarray, lt: np.ndarray, le: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):
        return _normalise_log(_lse(la[:, None] + lt, axis=0) + le)


def _log_backward(lb: np.ndarray, lt: np.ndarray, le: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):
        return _normalise_log(_lse(lt + (le + lb)[None, :], axis=1))
