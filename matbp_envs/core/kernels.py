"""Compiled slots (numba): the scheduling slot and the game's decoder and dynamics, fused.

Each kernel does, run by run, exactly the arithmetic of the numpy reference
(:mod:`matbp_envs.core.scheduling`, :mod:`matbp_envs.core.consensus`) in the same order, so the
two backends give the same bits: sums over agents follow numpy's pairwise summation (a
contiguous axis) or its sequential one (the agent axis of an (R, N, n) array); the top-C
selection builds the reference's 64-bit keys and finds the same C-th largest. Runs are
independent, so the parallel loop over runs cannot change a result.

Imported only when a core runs with ``backend="numba"`` (:mod:`matbp_envs.core.backend`).
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
import warnings

import numpy as np

try:
    import numba
    from llvmlite import ir
    from numba import njit, prange, types
    from numba.extending import intrinsic, overload
    from numba.np.random._constants import fi_double, ki_double, wi_double, ziggurat_nor_inv_r, ziggurat_nor_r
    from numba.np.random.generator_core import next_uint64
except ImportError:  # the numpy reference serves
    numba = None
    AVAILABLE = False
else:
    AVAILABLE = True

__all__ = [
    "AVAILABLE",
    "scheduling_slot",
    "consensus_observe",
    "consensus_apply",
    "fill_standard_normal",
    "sum_like_numpy",
    "PARALLEL_MIN",
    "rollout_threads",
    "SCORE_KINDS",
    "scheduling_rollout",
    "game_rollout",
    "COMPILE_NOTE",
    "cold_cache",
    "note_cold_cache",
]

# The loop over runs goes to numba's threads when a call has at least PARALLEL_MIN agent-slots
# (runs x agents, x slots for a rollout) and more than one run, on as many threads as the process
# may use cores (os.sched_getaffinity, capped by NUMBA_NUM_THREADS). Below it one thread is as
# fast: waking the threads (about 5 us) costs about what they share. Measured on a 2-core AMD
# EPYC (scheduling rollouts, N = 10..1000, R = 2..16): threads gain 0.8-1.2x below 2,000
# agent-slots, 1.4-2.0x from 4,000. A rollout also measures whether its threads gain (see
# _run_measured): on a machine whose cores are busy it falls back to one thread.
PARALLEL_MIN = 1 << 12
PROBE_MIN = 1 << 17  # agent-slots of one run: long enough (about 2 ms) to time it
GAIN_MIN = 1.1  # threads are kept when one run takes this much longer on one thread


if AVAILABLE:
    # cache=True keeps compiled kernels on disk (__pycache__ or NUMBA_CACHE_DIR) across processes
    _jit = dict(cache=not os.environ.get("MATBP_NO_KERNEL_CACHE"), nogil=True)
    _U = np.uint64

    @njit(**_jit)
    def _block_sum(a, lo, n):
        """numpy's pairwise sum of a block of n <= 128 values (8 accumulators). Unsigned
        indices: numba checks a signed index for wraparound, which keeps the loop scalar."""
        if n < 8:
            res = 0.0
            for i in range(lo, lo + n):
                res += a[i]
            return res
        u = _U(lo)
        r0, r1, r2, r3 = a[u], a[u + _U(1)], a[u + _U(2)], a[u + _U(3)]
        r4, r5, r6, r7 = a[u + _U(4)], a[u + _U(5)], a[u + _U(6)], a[u + _U(7)]
        i = _U(8)
        stop = _U(n - n % 8)
        while i < stop:
            j = u + i
            r0 += a[j]
            r1 += a[j + _U(1)]
            r2 += a[j + _U(2)]
            r3 += a[j + _U(3)]
            r4 += a[j + _U(4)]
            r5 += a[j + _U(5)]
            r6 += a[j + _U(6)]
            r7 += a[j + _U(7)]
            i += _U(8)
        res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
        for k in range(lo + np.int64(i), lo + n):
            res += a[k]
        return res

    @njit(**_jit)
    def _pairwise(a, lo, n):
        """numpy's pairwise sum of a[lo:lo + n]: halves (a multiple of 8 on the left) down to
        blocks of 128, added up the same tree (an explicit stack: cached kernels cannot recurse)."""
        if n <= 128:
            return _block_sum(a, lo, n)
        st_lo = np.empty(64, np.int64)
        st_n = np.empty(64, np.int64)
        st_phase = np.zeros(64, np.int64)
        vals = np.empty(64)
        sp, vp = 1, 0
        st_lo[0], st_n[0] = lo, n
        while sp > 0:
            t = sp - 1
            n_t = st_n[t]
            if n_t <= 128:
                vals[vp] = _block_sum(a, st_lo[t], n_t)
                vp += 1
                sp -= 1
                continue
            half = n_t // 2
            half -= half % 8
            if st_phase[t] == 0:
                st_phase[t] = 1
                st_lo[sp], st_n[sp], st_phase[sp] = st_lo[t], half, 0
                sp += 1
            elif st_phase[t] == 1:
                st_phase[t] = 2
                st_lo[sp], st_n[sp], st_phase[sp] = st_lo[t] + half, n_t - half, 0
                sp += 1
            else:
                vals[vp - 2] = vals[vp - 2] + vals[vp - 1]
                vp -= 1
                sp -= 1
        return vals[0]

    @njit(**_jit)
    def _row_sum(a):
        """``a.sum()`` of a contiguous 1-d row as numpy's reduction computes it."""
        return 0.0 + _pairwise(a, 0, a.size)

    @njit(**_jit)
    def _part_less(v, lo, hi, pivot):
        """Reorder v[lo:hi + 1] so that the values below pivot come first; returns their end.
        Branch-free (the comparisons of a selection are unpredictable)."""
        j = lo
        for i in range(lo, hi + 1):
            x = v[i]
            v[i] = v[j]
            v[j] = x
            j += x < pivot
        return j

    @njit(**_jit)
    def _part_leq(v, lo, hi, pivot):
        j = lo
        for i in range(lo, hi + 1):
            x = v[i]
            v[i] = v[j]
            v[j] = x
            j += x <= pivot
        return j

    @njit(**_jit)
    def _select(v, k):
        """The k-th smallest of v (0-based); v is reordered."""
        lo, hi = 0, v.size - 1
        while hi - lo > 8:
            a, b, c = v[lo], v[(lo + hi) >> 1], v[hi]  # median of three as the pivot
            if a < b:
                pivot = b if b < c else (c if a < c else a)
            else:
                pivot = a if a < c else (c if b < c else b)
            j = _part_less(v, lo, hi, pivot)
            if k < j:
                hi = j - 1
            elif j > lo:
                lo = j
            else:  # pivot is the smallest: split off the values equal to it
                j = _part_leq(v, lo, hi, pivot)
                if k < j:
                    return pivot
                lo = j
        for i in range(lo, hi + 1):  # a few left: selection by insertion
            x = v[i]
            j = i
            while j > lo and v[j - 1] > x:
                v[j] = v[j - 1]
                j -= 1
            v[j] = x
        return v[k]

    @njit(**_jit)
    def _kth(v, k, buf):
        """The k-th smallest of v (0-based; v is reordered, buf is scratch of v's size).

        Two pivots from a sorted sample bracket the k-th value; one branch-free pass counts the
        values below and gathers those between, which a small selection finishes. If the
        bracket misses (rare), the whole selection runs.
        """
        n = v.size
        if n < 256:
            return _select(v, k)
        s = 32
        sample = np.empty(s, np.uint64)
        step = n // s
        for i in range(s):
            x = v[i * step]
            j = i
            while j > 0 and sample[j - 1] > x:
                sample[j] = sample[j - 1]
                j -= 1
            sample[j] = x
        pos = (k * s) // n
        lo_p = sample[max(pos - 3, 0)]
        hi_p = sample[min(pos + 3, s - 1)]
        below = 0
        m = 0
        for i in range(n):
            x = v[i]
            below += x < lo_p
            buf[m] = x
            m += (x >= lo_p) & (x <= hi_p)
        if below <= k < below + m:
            return _select(buf[:m], k - below)
        return _select(v, k)

    @njit(**_jit)
    def _schedule_row(age, scores, sbits, raw, link, with_cost, out):
        """One run's slot, the reference's :meth:`SchedulingModel.step`.

        ``link``: (capacity (-1: not enforced), age_bits, erasure_cut (N,) uint64, max_age,
        flat_cost, offset: the cost table flattened and each agent's offset in it); ``out``:
        (next_age, sent, delivered, cost_row, key, work (2N scratch), counts = (requests,
        attempts, deliveries, saturated)). Returns the slot's mean cost (0.0 without with_cost).
        """
        capacity, age_bits, erasure_cut, max_age, flat_cost, offset = link
        next_age, sent, delivered, cost_row, key, work, counts = out
        n = age.size
        n_req = 0
        for i in range(n):
            q = scores[i] > 0
            sent[i] = q
            n_req += q
        if capacity >= 0 and n_req > capacity:
            rand_bits = 64 - 30 - age_bits
            rshift = _U(64 - rand_bits)
            n_work = 0
            for i in range(n):
                q = sent[i]
                high = (_U(sbits[i]) << _U(34)) | (_U(age[i]) << _U(rand_bits))
                # branch-free: a requester's key gets its score and age bits
                k = (raw[i] >> rshift) | (high & (_U(0) - _U(q)))
                # the C-th largest key is a requester's (theirs are above all others)
                work[n_work] = k
                n_work += q
                key[i] = k
            kth = _kth(work[:n_work], n_req - capacity, work[n : n + n_work])
            above = 0
            n_sel = 0
            for i in range(n):
                k = key[i]
                q = k >= kth
                sent[i] = q
                n_sel += q
                above += k > kth
            if n_sel != capacity:
                # the random bits collided at the boundary: order the tied agents by further bits
                width = max(0, 32 - rand_bits)
                mask = _U((1 << width) - 1)
                n_tied = n_sel - above
                tied = np.empty(n_tied, np.int64)
                low = np.empty(n_tied, np.float64)
                j = 0
                for i in range(n):
                    if key[i] == kth:
                        sent[i] = False
                        tied[j] = i
                        low[j] = -np.float64((raw[i] >> _U(32)) & mask)
                        j += 1
                order = np.argsort(low, kind="mergesort")
                for j in range(capacity - above):
                    sent[tied[order[j]]] = True
        attempts = 0
        deliveries = 0
        saturated = 0
        for i in range(n):
            a = age[i]
            if with_cost:
                cost_row[i] = flat_cost[offset[i] + a]
            s = sent[i]
            d = s & ((raw[i] & _U(0xFFFFFFFF)) >= erasure_cut[i])
            delivered[i] = d
            attempts += s
            deliveries += d
            a1 = a + 1
            a1 = max_age if a1 > max_age else a1  # min(a + 1, max_age) without a call
            a1 *= 1 - d
            next_age[i] = a1
            saturated += a1 == max_age
        counts[0] = n_req
        counts[1] = attempts
        counts[2] = deliveries
        counts[3] = saturated
        return _row_sum(cost_row) / n if with_cost else 0.0

    @njit(**_jit)
    def _schedule_serial(
        age, scores, sbits, raw, link, with_cost, next_age, sent, delivered, costs, counts, cost_rows, keys, work
    ):
        """R runs' slots (arrays (R, ...)) one after the other; ``link`` as in :func:`_schedule_row`."""
        for r in range(age.shape[0]):
            out = (next_age[r], sent[r], delivered[r], cost_rows[r], keys[r], work[r], counts[r])
            costs[r] = _schedule_row(age[r], scores[r], sbits[r], raw[r], link, with_cost, out)

    @njit(parallel=True, **_jit)
    def _schedule_parallel(
        age, scores, sbits, raw, link, with_cost, next_age, sent, delivered, costs, counts, cost_rows, keys, work
    ):
        """:func:`_schedule_serial` on numba's threads."""
        for r in prange(age.shape[0]):
            out = (next_age[r], sent[r], delivered[r], cost_rows[r], keys[r], work[r], counts[r])
            costs[r] = _schedule_row(age[r], scores[r], sbits[r], raw[r], link, with_cost, out)

    # -- PCG64 inline: numpy's generator without a call per draw ---------------------------
    #
    # numpy's PCG64 steps a 128-bit LCG, state = state * M + inc (mod 2^128), and outputs
    # rotr64(high ^ low, high >> 58) of the new state. Here a stream is 4 uint64 (state high,
    # low, inc high, low), read from the Generator before a rollout and written back after
    # it: the same integers, so the same draws and the same final state. A block of draws
    # runs 4 interleaved lanes, each stepped by M^4 (the LCG's jump), so that the multiplies
    # of successive draws do not wait on each other.

    _CHUNK = 128  # draws at a time where they are used at once: the scratch stays in L1
    _MH = _U(2549297995355413924)
    _ML = _U(4865540595714422341)

    @intrinsic
    def _muladd128(typingctx, shi, slo, mhi, mlo, chi, clo):
        """(s * m + c) mod 2^128 of 128-bit integers as (high, low) uint64 halves."""
        sig = types.UniTuple(types.uint64, 2)(*([types.uint64] * 6))

        def codegen(context, builder, signature, args):
            i64, i128 = ir.IntType(64), ir.IntType(128)
            sh = ir.Constant(i128, 64)

            def wide(h, lo):
                return builder.or_(builder.shl(builder.zext(h, i128), sh), builder.zext(lo, i128))

            r = builder.add(builder.mul(wide(args[0], args[1]), wide(args[2], args[3])), wide(args[4], args[5]))
            hi, lo = builder.trunc(builder.lshr(r, sh), i64), builder.trunc(r, i64)
            return context.make_tuple(builder, signature.return_type, [hi, lo])

        return sig, codegen

    @njit(inline="always", **_jit)
    def _pcg_out(hi, lo):
        x = hi ^ lo
        rot = hi >> _U(58)
        return (x >> rot) | (x << ((_U(64) - rot) & _U(63)))

    @njit(**_jit)
    def _pcg_step(st):
        """The next draw of stream st (4 uint64), as ``bit_generator.random_raw()``."""
        hi, lo = _muladd128(st[0], st[1], _MH, _ML, st[2], st[3])
        st[0] = hi
        st[1] = lo
        return _pcg_out(hi, lo)

    @njit(**_jit)
    def _pcg_fill(st, out):
        """out[:] = the next out.size draws of stream st (``bit_generator.random_raw(n)``)."""
        n = out.size
        sh, sl, ih, il = st[0], st[1], st[2], st[3]
        i = 0
        if n >= 8:
            zero = _U(0)
            m2h, m2l = _muladd128(_MH, _ML, _MH, _ML, zero, zero)
            m4h, m4l = _muladd128(m2h, m2l, m2h, m2l, zero, zero)
            c2h, c2l = _muladd128(ih, il, _MH, _ML, ih, il)  # inc (M + 1)
            p2h, p2l = _muladd128(m2h, m2l, zero, _U(1), zero, _U(1))  # M^2 + 1
            c4h, c4l = _muladd128(c2h, c2l, p2h, p2l, zero, zero)  # inc (M^3 + M^2 + M + 1)
            h0, l0 = _muladd128(sh, sl, _MH, _ML, ih, il)
            h1, l1 = _muladd128(h0, l0, _MH, _ML, ih, il)
            h2, l2 = _muladd128(h1, l1, _MH, _ML, ih, il)
            h3, l3 = _muladd128(h2, l2, _MH, _ML, ih, il)
            while True:
                out[i] = _pcg_out(h0, l0)
                out[i + 1] = _pcg_out(h1, l1)
                out[i + 2] = _pcg_out(h2, l2)
                out[i + 3] = _pcg_out(h3, l3)
                i += 4
                if i + 4 > n:
                    break
                h0, l0 = _muladd128(h0, l0, m4h, m4l, c4h, c4l)
                h1, l1 = _muladd128(h1, l1, m4h, m4l, c4h, c4l)
                h2, l2 = _muladd128(h2, l2, m4h, m4l, c4h, c4l)
                h3, l3 = _muladd128(h3, l3, m4h, m4l, c4h, c4l)
            sh, sl = h3, l3
        while i < n:
            sh, sl = _muladd128(sh, sl, _MH, _ML, ih, il)
            out[i] = _pcg_out(sh, sl)
            i += 1
        st[0] = sh
        st[1] = sl

    @njit(inline="always", **_jit)
    def _draw(st, buf, n, j):
        """Draw j of a slot: from the block buf[:n] drawn ahead, then from the stream."""
        if j < n:
            return buf[j], j + 1
        return _pcg_step(st), j + 1

    @njit(inline="always", **_jit)
    def _unit(st, buf, n, j):
        r, j = _draw(st, buf, n, j)  # numpy's next_double: 53 bits
        return np.float64(r >> _U(11)) * (1.0 / 9007199254740992.0), j

    @njit(inline="always", **_jit)
    def _first_try(r):
        """The ziggurat's first try on draw r: (x, idx, rabs, accepted)."""
        idx = r & _U(0xFF)
        r >>= _U(8)
        rabs = (r >> _U(1)) & _U(0x000FFFFFFFFFFFFF)
        x = np.float64(np.int64(rabs)) * wi_double[idx]  # rabs < 2^52: exact as uint64 or int64
        if r & _U(1):
            x = -x
        return x, idx, rabs, rabs < ki_double[idx]

    @njit(**_jit)
    def _normal_slow(st, buf, n, j, x, idx, rabs):
        """The ziggurat's rare branches (numpy's random_standard_normal after a first miss)."""
        while True:
            if idx == 0:
                while True:
                    u, j = _unit(st, buf, n, j)
                    xx = -ziggurat_nor_inv_r * np.log1p(-u)
                    u, j = _unit(st, buf, n, j)
                    yy = -np.log1p(-u)
                    if yy + yy > xx * xx:
                        if (rabs >> _U(8)) & _U(1):
                            return -(ziggurat_nor_r + xx), j
                        return ziggurat_nor_r + xx, j
            else:
                u, j = _unit(st, buf, n, j)
                if (fi_double[idx - 1] - fi_double[idx]) * u + fi_double[idx] < np.exp(-0.5 * x * x):
                    return x, j
            r, j = _draw(st, buf, n, j)
            x, idx, rabs, hit = _first_try(r)
            if hit:
                return x, j

    _M52 = _U(0x000FFFFFFFFFFFFF)
    _MAGIC = _U(0x4330000000000000)  # the bits of 2^52: (2^52 + k) - 2^52 = k exactly for k < 2^52

    @njit(**_jit)
    def _pcg_normals(st, buf, xs, miss, out):
        """out[:] = the next n = out.size standard normals of stream st (numpy's
        ``standard_normal(n)``); buf (uint64), xs (float64) and miss (int64): scratch of n.

        Every normal takes at least one draw, so a block of n draws is used up whole. First the
        ziggurat's first try on every draw of the block, in loops without branches or int-to-float
        conversions (vector code; NaN marks a miss), which then list the misses; the hits between
        two misses are copied as they are, and a miss runs the rare branches on the draws after
        it; normals left past the block draw one by one from the stream."""
        n = out.size
        _pcg_fill(st, buf[:n])
        bits = xs.view(np.uint64)
        for j in range(n):
            bits[j] = ((buf[j] >> _U(9)) & _M52) | _MAGIC
        for j in range(n):
            r = buf[j]
            idx = r & _U(0xFF)
            x = (xs[j] - 4503599627370496.0) * wi_double[idx]  # numpy's rabs * wi[idx]
            x = -x if (r >> _U(8)) & _U(1) else x
            xs[j] = x if ((r >> _U(9)) & _M52) < ki_double[idx] else np.nan
        m = 0
        for j in range(n):
            miss[m] = j
            m += xs[j] != xs[j]
        i = 0  # the next normal
        j = 0  # the next draw of the block
        p = 0  # the next miss at or after j
        while i < n:
            if j >= n:  # past the block
                x, idx, rabs, hit = _first_try(_pcg_step(st))
                if hit:
                    out[i] = x
                else:
                    out[i], j = _normal_slow(st, buf, n, n, x, idx, rabs)
                i += 1
                continue
            while p < m and miss[p] < j:  # misses whose draws a rare branch used
                p += 1
            stop = miss[p] if p < m else n
            ui, uj = _U(i), _U(j)  # unsigned: numba then needs no check for negative indices
            for t in range(_U(stop - j)):
                out[ui + t] = xs[uj + t]
            i += stop - j
            j = stop
            if j < n:
                x, idx, rabs, hit = _first_try(buf[j])
                out[i], j = _normal_slow(st, buf, n, j + 1, x, idx, rabs)
                i += 1

    @njit(**_jit)
    def _fill_normal(rng, out):
        flat = out.reshape(-1)
        for i in range(flat.size):
            flat[i] = rng.standard_normal()

    @njit(parallel=True, **_jit)
    def _fill_normal_runs(rngs, out):
        for r in prange(len(rngs)):
            _fill_normal(rngs[r], out[r])

    # -- the game -------------------------------------------------------------------------

    @njit(inline="always", **_jit)  # inlined by numba: a call would keep the loops scalar
    def _clip(v, bound):
        return bound if v > bound else (-bound if v < -bound else v)

    @njit(**_jit)
    def _observe_run(Z, X, U_prev, delivered, a, b, terms_a, terms_b, scalar, use_b, advance, bound):
        """One run: Z (N, n), X (N, n), U_prev (N, m), delivered (N,)."""
        N, n = Z.shape
        m = U_prev.shape[1]
        if advance:
            if scalar:
                for i in range(N):
                    z = Z[i, 0] * a[i, 0, 0]
                    if use_b:
                        z += U_prev[i, 0] * b[i, 0, 0]
                    Z[i, 0] = _clip(z, bound)
            else:
                new = np.empty(n)
                for i in range(N):
                    for p in range(n):
                        z = 0.0
                        for q in range(n):
                            if terms_a[p, q]:
                                z += a[i, p, q] * Z[i, q]
                        for q in range(m):
                            if terms_b[p, q]:
                                z += b[i, p, q] * U_prev[i, q]
                        new[p] = z
                    for p in range(n):
                        Z[i, p] = _clip(new[p], bound)
        for i in range(N):
            if delivered[i]:
                for p in range(n):
                    Z[i, p] = X[i, p]

    @njit(**_jit)
    def _observe_serial(Z, X, U_prev, delivered, a, b, terms_a, terms_b, scalar, use_b, advance, bound):
        for r in range(Z.shape[0]):
            _observe_run(Z[r], X[r], U_prev[r], delivered[r], a, b, terms_a, terms_b, scalar, use_b, advance, bound)

    @njit(parallel=True, **_jit)
    def _observe_parallel(Z, X, U_prev, delivered, a, b, terms_a, terms_b, scalar, use_b, advance, bound):
        for r in prange(Z.shape[0]):
            _observe_run(Z[r], X[r], U_prev[r], delivered[r], a, b, terms_a, terms_b, scalar, use_b, advance, bound)

    @njit(**_jit)
    def _quad(mat, terms, v, i):
        out = 0.0
        for p in range(terms.shape[0]):
            for q in range(terms.shape[1]):
                if terms[p, q]:
                    out += mat[i, p, q] * (v[p] * v[q])
        return out

    @njit(**_jit)
    def _apply_run(X, U, noise, cost, a, b, qm, rm, terms_a, terms_b, terms_q, terms_r, scalar, bound):
        """One run: X (N, n), U (N, m), noise (N, n), cost (N,)."""
        N, n = X.shape
        m = U.shape[1]
        mean = np.zeros(n)
        if n == 1:
            mean[0] = _row_sum(X[:, 0].copy()) / N
        else:  # numpy sums the middle axis of (R, N, n) agent by agent
            for i in range(N):
                for p in range(n):
                    mean[p] += X[i, p]
            for p in range(n):
                mean[p] /= N
        if scalar:
            for i in range(N):
                x, u = X[i, 0], U[i, 0]
                d = x - mean[0]
                c = d * d
                c *= qm[i, 0, 0]
                c += (u * u) * rm[i, 0, 0]
                cost[i] = c
                x = x * a[i, 0, 0]
                x += u * b[i, 0, 0]
                x += noise[i, 0]
                X[i, 0] = _clip(x, bound)
        else:
            d = np.empty(n)
            new = np.empty(n)
            for i in range(N):
                for p in range(n):
                    d[p] = X[i, p] - mean[p]
                cost[i] = _quad(qm, terms_q, d, i) + _quad(rm, terms_r, U[i], i)
                for p in range(n):
                    z = 0.0
                    for q in range(n):
                        if terms_a[p, q]:
                            z += a[i, p, q] * X[i, q]
                    for q in range(m):
                        if terms_b[p, q]:
                            z += b[i, p, q] * U[i, q]
                    new[p] = z + noise[i, p]
                for p in range(n):
                    X[i, p] = _clip(new[p], bound)

    @njit(**_jit)
    def _apply_serial(X, U, noise, cost, a, b, qm, rm, terms_a, terms_b, terms_q, terms_r, scalar, bound):
        for r in range(X.shape[0]):
            _apply_run(X[r], U[r], noise[r], cost[r], a, b, qm, rm, terms_a, terms_b, terms_q, terms_r, scalar, bound)

    @njit(parallel=True, **_jit)
    def _apply_parallel(X, U, noise, cost, a, b, qm, rm, terms_a, terms_b, terms_q, terms_r, scalar, bound):
        for r in prange(X.shape[0]):
            _apply_run(X[r], U[r], noise[r], cost[r], a, b, qm, rm, terms_a, terms_b, terms_q, terms_r, scalar, bound)

    # -- whole rollouts: every slot of every run in one call ----------------------------------
    #
    # A run's streams are either PCG64 states stepped inline (4 uint64 each, copied in and out of
    # the Generators by the Python wrappers) or, for another bit generator, numpy's Generators as
    # numba holds them. One body serves both: the draws go through _fill_raw and _fill_normals,
    # which numba resolves by the stream's type when it compiles. Both give the draws of numpy's
    # ``random_raw`` and ``standard_normal`` in the same order.

    def _fill_raw(stream, out):
        """out[:] = the next out.size raw draws of ``stream``."""

    @overload(_fill_raw, jit_options=_jit)
    def _fill_raw_impl(stream, out):
        if isinstance(stream, types.Array):  # a PCG64 state

            def fill(stream, out):
                _pcg_fill(stream, out)

        else:  # a bit generator

            def fill(stream, out):
                for i in range(out.size):
                    out[i] = next_uint64(stream)

        return fill

    def _fill_normals(stream, scratch, out):
        """out[:] = the next out.size standard normals of ``stream`` (scratch: three arrays of
        out.size, uint64, float64 and int64, for the inline PCG64)."""

    @overload(_fill_normals, jit_options=_jit)
    def _fill_normals_impl(stream, scratch, out):
        if isinstance(stream, types.Array):

            def fill(stream, scratch, out):
                _pcg_normals(stream, scratch[0], scratch[1], scratch[2], out)

        else:  # a Generator

            def fill(stream, scratch, out):
                for i in range(out.size):
                    out[i] = stream.standard_normal()

        return fill

    @njit(**_jit)
    def _rule_scores(rule, age, stream, raw_s, pointer, sc):
        """One run's reference scores for one slot into sc; returns the round-robin pointer of
        the next slot. ``rule``: (kind as in SCORE_KINDS, table, toffset, kappa, eta_int,
        randomised, idle, rr_cap), see :class:`~matbp_envs.core.scheduling.ScoreRule`; the
        randomised kinds draw from the scheduler's ``stream``, _CHUNK at a time into raw_s."""
        kind, table, toffset, kappa, eta_int, randomised, idle, rr_cap = rule
        n = age.size
        one = np.float32(1.0)
        if kind == 0:  # table by type and AoI
            for i in range(n):
                sc[i] = table[toffset[i] + age[i]]
        elif kind == 1:  # thresholds, randomised at the boundary
            if randomised:
                for lo in range(0, n, _CHUNK):
                    hi = min(lo + _CHUNK, n)
                    _fill_raw(stream, raw_s[: hi - lo])
                    for i in range(lo, hi):
                        a, k = age[i], kappa[i]
                        hit = (a > k) | ((a == k) & ((raw_s[i - lo] >> _U(11)) < eta_int[i]))
                        sc[i] = one if hit else idle
            else:
                for i in range(n):
                    sc[i] = one if age[i] >= kappa[i] else idle
        elif kind == 2:  # uniform random
            for lo in range(0, n, _CHUNK):
                hi = min(lo + _CHUNK, n)
                _fill_raw(stream, raw_s[: hi - lo])
                for i in range(lo, hi):
                    sc[i] = np.float32((raw_s[i - lo] >> _U(40)) + _U(1)) * np.float32(2.0**-24)
        else:  # round robin
            for i in range(n):
                sc[i] = one if (i - pointer) % n < rr_cap else -one
            pointer = (pointer + rr_cap) % n
        return pointer

    @njit(**_jit)
    def _slot_scratch(age):
        """One run's work arrays of a slot: (age_next, sent, delivered, cost_row, key, work, counts)."""
        N = age.size
        return (
            np.empty_like(age),
            np.empty(N, np.bool_),
            np.empty(N, np.bool_),
            np.empty(N),
            np.empty(N, np.uint64),
            np.empty(2 * N, np.uint64),
            np.zeros(4, np.int64),
        )

    @njit(**_jit)
    def _scheduling_run(cst, sst, age, rule, link, burn_in, horizon):
        """One run of the scheduling problem from ``age`` (a copy the run may keep), channel
        stream cst, scheduler stream sst; ``link`` as in :func:`_schedule_row`. Returns (the
        final age, summed costs and attempts after the burn-in, most attempts, agent-slots at
        the cap)."""
        N = age.size
        scratch = _slot_scratch(age)
        age_next, counts = scratch[0], scratch[6]
        sc = np.empty(N, np.float32)
        sb = sc.view(np.uint32)
        raw = np.empty(N, np.uint64)
        raw_s = np.empty(min(N, _CHUNK), np.uint64)
        pointer = 0
        tc, ta, mx, sat = 0.0, 0.0, 0, 0
        for k in range(burn_in + horizon):
            pointer = _rule_scores(rule, age, sst, raw_s, pointer, sc)
            _fill_raw(cst, raw)
            c = _schedule_row(age, sc, sb, raw, link, True, (age_next,) + scratch[1:])
            age, age_next = age_next, age  # two buffers: the age loop above is vector code
            if k >= burn_in:
                tc += c
                ta += counts[1]
            mx = max(mx, counts[1])
            sat += counts[3]
        return age, tc, ta, mx, sat

    @njit(parallel=True, **_jit)
    def _scheduling_rollout(streams, age0, rule, link, burn_in, horizon, out):
        """R runs on inline PCG64 streams (R, 2, 4): channel, scheduler; ``out``: (R,) arrays
        of the summed costs, summed attempts, most attempts and agent-slots at the cap."""
        for r in prange(age0.shape[0]):
            rr = np.int64(r)
            # what a run changes is local (copied in, written back): runs side by side in
            # memory would otherwise share cache lines between threads at every slot
            cst = streams[rr, 0].copy()
            sst = streams[rr, 1].copy()
            age, tc, ta, mx, sat = _scheduling_run(cst, sst, age0[rr].copy(), rule, link, burn_in, horizon)
            out[0][rr], out[1][rr], out[2][rr], out[3][rr] = tc, ta, mx, sat
            age0[rr] = age
            streams[rr, 0] = cst
            streams[rr, 1] = sst

    @njit(parallel=True, **_jit)
    def _scheduling_rollout_bitgen(chan, sgens, age0, rule, link, burn_in, horizon, out):
        """:func:`_scheduling_rollout` on R channel and R scheduler Generators of another bit generator."""
        for r in prange(age0.shape[0]):
            rr = np.int64(r)
            cbg, sbg = chan[rr].bit_generator, sgens[rr].bit_generator
            age, tc, ta, mx, sat = _scheduling_run(cbg, sbg, age0[rr].copy(), rule, link, burn_in, horizon)
            out[0][rr], out[1][rr], out[2][rr], out[3][rr] = tc, ta, mx, sat
            age0[rr] = age

    @njit(**_jit)
    def _type_coefficients(a, b, qm, rm, sw, gain, type_start):
        """Scalar types: a, b, q, r, sqrt(C_W) and the gain of each type, (types, 6) (agents are
        ordered by type and share their type's coefficients)."""
        n_types = type_start.size - 1
        coef = np.zeros((n_types, 6))
        for t in range(n_types):
            i = type_start[t]
            if i < type_start[t + 1]:
                coef[t, 0], coef[t, 1], coef[t, 2] = a[i, 0, 0], b[i, 0, 0], qm[i, 0, 0]
                coef[t, 3], coef[t, 4], coef[t, 5] = rm[i, 0, 0], sw[i, 0, 0], gain[t, 0, 0]
        return coef

    @njit(**_jit)
    def _scalar_game_slot(X, Z, U, delivered, cost, coef, off, type_start, zero, use_b, advance, bound, normals):
        """The game's slot after the scheduling, for scalar types: decoder, control, noise, cost
        and dynamics (each agent's arithmetic as the reference's). X, Z, U, delivered, cost and
        normals (drawn before, in agent order): (N,); coef: :func:`_type_coefficients`; off:
        this slot's control offset of each type. A loop over one type's agents holds its
        coefficients as scalars: fewer arrays to stream, and vector code."""
        N = X.shape[0]
        mean = _row_sum(X) / N
        for t in range(type_start.size - 1):
            a, b, q, r, sw, g = coef[t, 0], coef[t, 1], coef[t, 2], coef[t, 3], coef[t, 4], coef[t, 5]
            o = off[t]
            lo, hi = type_start[t], type_start[t + 1]
            # one type's slices, indexed from 0: numba then needs no check for negative indices
            Xt, Zt, Ut, dt, ct, nt = X[lo:hi], Z[lo:hi], U[lo:hi], delivered[lo:hi], cost[lo:hi], normals[lo:hi]
            for i in range(hi - lo):
                x = Xt[i]
                z = Zt[i]
                if advance:
                    z = z * a
                    if use_b:
                        z += Ut[i] * b
                    z = _clip(z, bound)
                z = x if dt[i] else z
                Zt[i] = z
                if zero:
                    u = 0.0
                else:
                    u = z * g
                    u += o
                    u = -u
                Ut[i] = u
                w = nt[i] * sw
                d = x - mean
                c = d * d
                c *= q
                c += (u * u) * r
                ct[i] = c
                x = x * a
                x += u * b
                x += w
                Xt[i] = _clip(x, bound)

    @njit(**_jit)
    def _game_run(run_streams, state, rule, link, dynamics, control, coef, by_type, burn_in, horizon):
        """One run of the game: ``run_streams`` (channel, scheduler, noise), ``state`` (X, Z,
        U_prev, age: this run's copies, advanced in place but for the age, returned), ``link``
        as in :func:`_schedule_row`, ``dynamics`` (A, B, Q, R, sqrt C_W per agent, their terms
        masks, scalar, use_B, bound), ``control`` (zero?, gain, offsets, type_index,
        type_start), ``coef``: :func:`_type_coefficients` for scalar types. Adds the costs after
        the burn-in to ``by_type``; returns (the final age, attempts and deliveries after the
        burn-in, the most attempts)."""
        cst, sst, nst = run_streams
        Xr, Zr, Ur, age = state
        a, b, qm, rm, sw, terms_a, terms_b, terms_q, terms_r, terms_w, scalar, use_b, bound = dynamics
        ctl_zero, gain, offsets, type_index, type_start = control
        N, n, m = Xr.shape[0], Xr.shape[1], Ur.shape[1]
        n_types = type_start.size - 1
        last = offsets.shape[0] - 1  # the zero controller has no offsets
        scratch = _slot_scratch(age)
        age_next, cost_row, counts = scratch[0], scratch[3], scratch[6]
        no_cost = np.empty(1)
        sc = np.empty(N, np.float32)
        sb = sc.view(np.uint32)
        raw = np.empty(N, np.uint64)
        raw_s = np.empty(min(N, _CHUNK), np.uint64)
        w = np.empty((N, n))
        z = np.empty(n)
        normals = np.empty(N * n)
        noise_scratch = (np.empty(N * n, np.uint64), np.empty(N * n), np.empty(N * n, np.int64))
        pointer = 0
        att, dlv, mx = 0.0, 0.0, 0
        for k in range(burn_in + horizon):
            pointer = _rule_scores(rule, age, sst, raw_s, pointer, sc)
            _fill_raw(cst, raw)
            delivered = scratch[2]
            _schedule_row(age, sc, sb, raw, link, False, (age_next, scratch[1], delivered, no_cost) + scratch[4:])
            age, age_next = age_next, age  # two buffers: the age loop above is vector code
            _fill_normals(nst, noise_scratch, normals)
            if scalar:
                _scalar_game_slot(
                    Xr.reshape(N),
                    Zr.reshape(N),
                    Ur.reshape(N),
                    delivered,
                    cost_row,
                    coef,
                    offsets[min(k, last), :, 0],
                    type_start,
                    ctl_zero,
                    use_b,
                    k > 0,
                    bound,
                    normals,
                )
            else:
                _observe_run(Zr, Xr, Ur, delivered, a, b, terms_a, terms_b, scalar, use_b, k > 0, bound)
                # the controller: U_k from Z_k (U_{k-1} is no longer needed)
                for i in range(N):
                    t = type_index[i]
                    for j in range(m):
                        if ctl_zero:
                            Ur[i, j] = 0.0
                        else:
                            u = Zr[i, 0] * gain[t, 0, j]
                            for p in range(1, n):
                                u += Zr[i, p] * gain[t, p, j]
                            u += offsets[k, t, j]
                            Ur[i, j] = -u
                # process noise W_k, in the order the reference draws its blocks
                for i in range(N):
                    for p in range(n):
                        z[p] = normals[i * n + p]
                    for p in range(n):
                        v = 0.0
                        for q in range(n):
                            if terms_w[p, q]:
                                v += sw[i, p, q] * z[q]
                        w[i, p] = v
                _apply_run(Xr, Ur, w, cost_row, a, b, qm, rm, terms_a, terms_b, terms_q, terms_r, scalar, bound)
            if k >= burn_in:
                for t in range(n_types):
                    lo = type_start[t]
                    by_type[t] += 0.0 + _pairwise(cost_row, lo, type_start[t + 1] - lo)
                att += counts[1]
                dlv += counts[2]
            mx = max(mx, counts[1])
        return age, att, dlv, mx

    @njit(**_jit)
    def _game_coefficients(dynamics, control):
        a, b, qm, rm, sw, scalar = dynamics[0], dynamics[1], dynamics[2], dynamics[3], dynamics[4], dynamics[10]
        gain, type_start = control[1], control[4]
        if scalar:
            return _type_coefficients(a, b, qm, rm, sw, gain, type_start)
        return np.zeros((type_start.size - 1, 6))

    @njit(parallel=True, **_jit)
    def _game_rollout(streams, state, rule, link, dynamics, control, burn_in, horizon, out):
        """R runs of the game on inline PCG64 streams (R, 3, 4): channel, scheduler, noise;
        ``state``: (X, Z, U_prev, age) of the R runs, advanced in place; ``out``: the summed
        costs by type (R, n_types), attempts and deliveries (R,) after the burn-in and the most
        attempts (R,)."""
        X, Z, U, age0 = state
        coef = _game_coefficients(dynamics, control)
        for r in prange(age0.shape[0]):
            rr = np.int64(r)
            # what a run changes is local (copied in, written back): runs side by side in
            # memory would otherwise share cache lines between threads at every slot
            cst, sst, nst = streams[rr, 0].copy(), streams[rr, 1].copy(), streams[rr, 2].copy()
            run_state = (X[rr].copy(), Z[rr].copy(), U[rr].copy(), age0[rr].copy())
            bt = np.zeros(coef.shape[0])
            age, att, dlv, mx = _game_run(
                (cst, sst, nst), run_state, rule, link, dynamics, control, coef, bt, burn_in, horizon
            )
            out[0][rr] = bt
            out[1][rr], out[2][rr], out[3][rr] = att, dlv, mx
            age0[rr], X[rr], Z[rr], U[rr] = age, run_state[0], run_state[1], run_state[2]
            streams[rr, 0] = cst
            streams[rr, 1] = sst
            streams[rr, 2] = nst

    @njit(parallel=True, **_jit)
    def _game_rollout_bitgen(chan, sgens, noise, state, rule, link, dynamics, control, burn_in, horizon, out):
        """:func:`_game_rollout` on R channel, scheduler and noise Generators of another bit generator."""
        X, Z, U, age0 = state
        coef = _game_coefficients(dynamics, control)
        for r in prange(age0.shape[0]):
            rr = np.int64(r)
            run_streams = (chan[rr].bit_generator, sgens[rr].bit_generator, noise[rr])
            run_state = (X[rr].copy(), Z[rr].copy(), U[rr].copy(), age0[rr].copy())
            bt = np.zeros(coef.shape[0])
            age, att, dlv, mx = _game_run(
                run_streams, run_state, rule, link, dynamics, control, coef, bt, burn_in, horizon
            )
            out[0][rr] = bt
            out[1][rr], out[2][rr], out[3][rr] = att, dlv, mx
            age0[rr], X[rr], Z[rr], U[rr] = age, run_state[0], run_state[1], run_state[2]


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity), capped by numba's thread pool."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, numba.config.NUMBA_NUM_THREADS))


def threads_for(work: int, runs: int) -> int:
    """How many threads a call of ``work`` agent-slots over ``runs`` runs uses."""
    if runs < 2 or work < PARALLEL_MIN:
        return 1
    return min(usable_cores(), runs)


@contextlib.contextmanager
def _threads(threads: int):
    """numba's threads for the parallel kernels called inside, each thread taking one run at a
    time (dynamic chunks: a thread on a busy core takes fewer)."""
    before = numba.get_num_threads()
    chunk = numba.get_parallel_chunksize()
    numba.set_num_threads(threads)
    numba.set_parallel_chunksize(1)
    try:
        yield threads
    finally:
        numba.set_parallel_chunksize(chunk)
        numba.set_num_threads(before)


_GAIN: dict = {}  # rollout kernel -> its last measured gain (one run's time on one thread / on the threads)
_LAST: dict = {}  # the last rollout: threads, measured gain


def rollout_threads() -> dict:
    """How the last rollout of this process ran: ``threads``, the numba threads over most of its
    runs, and ``gain``, the gain of threads it measured or followed (None: not measured)."""
    return dict(_LAST)


def _run_measured(kernel, run, n_runs: int, run_work: int) -> None:
    """``run(lo, hi)`` runs runs lo..hi-1 of a rollout on ``kernel`` (``run_work`` agent-slots
    per run).

    With :func:`threads_for` above one, a rollout long enough to time one run (PROBE_MIN) runs
    one run alone, then the others on the threads, and keeps the gain: one run's time alone over
    one run's time on the threads (their wake-up included). After a gain below GAIN_MIN the
    next rollout of the kernel runs on one thread but for its last 2 runs per thread, which
    measure again. A rollout too short to time follows the last gain of its kernel (threads
    before any); the first call of a kernel, which compiles or loads it, is not kept. Runs are
    independent (streams and state of their own): how they are spread cannot change a result.
    """
    threads = threads_for(n_runs * run_work, n_runs)
    gain = _GAIN.get(kernel) if threads > 1 else None
    if threads > 1 and run_work >= PROBE_MIN and n_runs >= 2 * threads + 1:
        split = 1 if gain is None or gain >= GAIN_MIN else n_runs - 2 * threads
        loaded = bool(getattr(kernel, "signatures", True))
        with _threads(1):
            t = time.perf_counter()
            run(0, split)
            alone = (time.perf_counter() - t) / split
        with _threads(threads):
            t = time.perf_counter()
            run(split, n_runs)
            on_threads = (time.perf_counter() - t) / (n_runs - split)
        gain = alone / max(on_threads, 1e-9)
        if loaded:
            _GAIN[kernel] = gain
        used = threads if split == 1 else 1
    else:
        used = 1 if gain is not None and gain < GAIN_MIN else threads
        with _threads(used):
            run(0, n_runs)
    _LAST.clear()
    _LAST.update(threads=used, gain=gain)


def _pick(serial, parallel, work: int, runs: int):
    return parallel if threads_for(work, runs) > 1 else serial


def scheduling_slot(
    age, scores, raw, capacity, age_bits, erasure_cut, max_age, flat_cost, offset, with_cost, scratch=None
):
    """The compiled :meth:`SchedulingModel.step <matbp_envs.core.scheduling.SchedulingModel.step>`
    body: returns (next_age, sent, delivered, costs or None, counts (R, 4)).

    ``erasure_cut``: every agent's erasure cut, uint64 (N,) (erased iff the draw's low 32 bits
    fall below it); ``scratch``: a dict that keeps the work arrays between calls (None: fresh ones).
    """
    R, N = age.shape
    scores = np.ascontiguousarray(scores, dtype=np.float32)
    next_age = np.empty((R, N), dtype=age.dtype)
    sent = np.empty((R, N), dtype=np.bool_)
    delivered = np.empty((R, N), dtype=np.bool_)
    costs = np.empty(R)
    counts = np.empty((R, 4), dtype=np.int64)
    work = None if scratch is None else scratch.get((R, N))
    if work is None:
        work = (np.empty((R, N)), np.empty((R, N), np.uint64), np.empty((R, 2 * N), np.uint64))
        if scratch is not None:
            scratch[(R, N)] = work
    kernel = _pick(_schedule_serial, _schedule_parallel, R * N, R)
    note_cold_cache(kernel)
    link = (-1 if capacity is None else capacity, age_bits, erasure_cut, max_age, flat_cost, offset)
    kernel(age, scores, scores.view(np.uint32), raw, link, with_cost, next_age, sent, delivered, costs, counts, *work)
    return next_age, sent, delivered, (costs if with_cost else None), counts


def consensus_observe(Z, X, U_prev, delivered, coefs, advance, bound):
    """Z_k = A Z_{k-1} + B U_{k-1} (if ``advance``), saturated; then Z = X where delivered."""
    kernel = _pick(_observe_serial, _observe_parallel, Z.size, Z.shape[0])
    note_cold_cache(kernel)
    kernel(
        Z,
        X,
        U_prev,
        delivered,
        coefs["A"],
        coefs["B"],
        coefs["terms_A"],
        coefs["terms_B"],
        coefs["scalar"],
        coefs["use_B"],
        bool(advance),
        float(bound),
    )


def consensus_apply(X, U, noise, coefs, bound):
    """Each agent's slot cost (R, N); X becomes X_{k+1} in place."""
    cost = np.empty(X.shape[:2])
    kernel = _pick(_apply_serial, _apply_parallel, X.size, X.shape[0])
    note_cold_cache(kernel)
    kernel(
        X,
        U,
        noise,
        cost,
        coefs["A"],
        coefs["B"],
        coefs["Q"],
        coefs["R"],
        coefs["terms_A"],
        coefs["terms_B"],
        coefs["terms_Q"],
        coefs["terms_R"],
        coefs["scalar"],
        float(bound),
    )
    return cost


SCORE_KINDS = {"table": 0, "threshold": 1, "random": 2, "round-robin": 3}


def _rule_args(rule, n_agents: int) -> tuple:
    """A ScoreRule as the kernels' fixed argument types (unused fields as small dummies)."""
    empty_i = np.zeros(n_agents, np.int64)
    table = rule.table if rule.table is not None else np.zeros((1, 1), np.float32)
    return (
        SCORE_KINDS[rule.kind],
        np.ascontiguousarray(table, dtype=np.float32).reshape(-1),
        empty_i if rule.offset is None else np.ascontiguousarray(rule.offset, dtype=np.int64),
        empty_i if rule.kappa is None else np.ascontiguousarray(rule.kappa, dtype=np.int64),
        np.zeros(n_agents, np.uint64) if rule.eta_int is None else np.ascontiguousarray(rule.eta_int, dtype=np.uint64),
        bool(rule.randomised),
        np.float32(rule.idle),
        int(rule.capacity),
    )


_LOW64 = (1 << 64) - 1


def _pcg_states(*generator_lists) -> np.ndarray | None:
    """The PCG64 streams of k lists of R Generators as (R, k, 4) uint64 (state high, low, inc
    high, low), for the kernels that step them inline; None if one is not a PCG64."""
    n_runs = len(generator_lists[0])
    out = np.empty((n_runs, len(generator_lists), 4), np.uint64)
    for k, gens in enumerate(generator_lists):
        for r, g in enumerate(gens):
            bg = g.bit_generator
            if type(bg) is not np.random.PCG64:
                return None
            st = bg.state["state"]
            s, inc = st["state"], st["inc"]
            out[r, k] = (s >> 64, s & _LOW64, inc >> 64, inc & _LOW64)
    return out


def _set_pcg_states(streams, *generator_lists) -> None:
    """Write the streams the kernels advanced back into their Generators."""
    for k, gens in enumerate(generator_lists):
        for r, g in enumerate(gens):
            bg = g.bit_generator
            full = bg.state
            hi, lo, inc_hi, inc_lo = (int(x) for x in streams[r, k])
            full["state"] = {"state": (hi << 64) | lo, "inc": (inc_hi << 64) | inc_lo}
            bg.state = full


def _generators(gens) -> list:
    # a plain (reflected) list: a typed List would compile its methods in every process
    return list(gens)


def scheduling_rollout(
    rule,
    channel_rngs,
    scheduler_rngs,
    age,
    capacity,
    age_bits,
    erasure_cut,
    max_age,
    flat_cost,
    offset,
    burn_in,
    horizon,
):
    """Every slot of every run in one call; ``age`` (R, N) advances in place.

    Returns per run: the summed slot costs and attempts after the burn-in, the most attempts in
    a slot and the agent-slots at the AoI cap (over every slot).
    """
    R, N = age.shape
    out = (np.zeros(R), np.zeros(R), np.zeros(R, np.int64), np.zeros(R, np.int64))
    streams = _pcg_states(channel_rngs, scheduler_rngs)
    per_run = (streams,) if streams is not None else (_generators(channel_rngs), _generators(scheduler_rngs))
    kernel = _scheduling_rollout if streams is not None else _scheduling_rollout_bitgen
    note_cold_cache(kernel)
    rule = _rule_args(rule, N)
    link = (
        -1 if capacity is None else int(capacity),
        int(age_bits),
        np.ascontiguousarray(np.broadcast_to(erasure_cut, (N,)), dtype=np.uint64),
        int(max_age),
        flat_cost,
        offset,
    )

    def run(lo, hi):
        rows = tuple(x[lo:hi] for x in out)
        kernel(*(x[lo:hi] for x in per_run), age[lo:hi], rule, link, int(burn_in), int(horizon), rows)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", numba.NumbaPendingDeprecationWarning)  # numba's notice on list arguments
        _run_measured(kernel, run, R, N * (int(burn_in) + int(horizon)))
    if streams is not None:
        _set_pcg_states(streams, channel_rngs, scheduler_rngs)
    return out


def _check_ordered_by_type(coefs, type_index, type_start) -> None:
    """The game rollout reads a scalar type's coefficients once per type: agents must be
    ordered by type and share their type's A, B, Q, R and C_W (as a Network's do)."""
    counts = np.diff(type_start)
    if not np.array_equal(type_index, np.repeat(np.arange(counts.size), counts)):
        raise ValueError("game_rollout needs the agents ordered by type (type_index by type_start)")
    if coefs["scalar"]:
        first = np.minimum(type_start[:-1], max(type_index.size - 1, 0))
        for name in ("A", "B", "Q", "R", "W"):
            v = coefs[name][:, 0, 0]
            if not np.array_equal(v, np.repeat(v[first], counts)):
                raise ValueError(f"game_rollout needs one {name} per type, got several within a type")


def game_rollout(
    rule,
    feedback,
    state,
    capacity,
    age_bits,
    erasure_cut,
    max_age,
    coefs,
    type_index,
    type_start,
    burn_in,
    horizon,
    bound,
):
    """Every slot of every run of the game in one call (the state's arrays advance in place).

    Returns per run: the summed costs by type and the attempts and deliveries after the
    burn-in, and the most attempts in a slot.
    """
    R, N = state.age.shape
    _check_ordered_by_type(coefs, type_index, type_start)
    by_type = np.zeros((R, type_start.size - 1))
    out = (np.zeros(R), np.zeros(R), np.zeros(R, np.int64))
    gens = (state.channel_rngs, state.scheduler_rngs, state.noise_rngs)
    streams = _pcg_states(*gens)
    per_run = (streams,) if streams is not None else tuple(_generators(g) for g in gens)
    kernel = _game_rollout if streams is not None else _game_rollout_bitgen
    note_cold_cache(kernel)
    rule = _rule_args(rule, N)
    # the game's slot costs are the agents' own: the scheduling cost table is not read
    link = (
        -1 if capacity is None else int(capacity),
        int(age_bits),
        np.ascontiguousarray(np.broadcast_to(erasure_cut, (N,)), dtype=np.uint64),
        int(max_age),
        np.empty(1),
        np.zeros(N, np.int64),
    )
    dynamics = tuple(coefs[k] for k in ("A", "B", "Q", "R", "W", "terms_A", "terms_B", "terms_Q", "terms_R", "terms_W"))
    dynamics += (coefs["scalar"], coefs["use_B"], float(bound))
    control = (
        feedback.kind == "zero",
        np.ascontiguousarray(feedback.gain, dtype=np.float64),
        np.ascontiguousarray(feedback.offsets, dtype=np.float64),
        np.ascontiguousarray(type_index, dtype=np.int64),
        np.ascontiguousarray(type_start, dtype=np.int64),
    )

    def run(lo, hi):
        rows = (state.X[lo:hi], state.Z[lo:hi], state.U_prev[lo:hi], state.age[lo:hi])
        results = (by_type[lo:hi], *(x[lo:hi] for x in out))
        kernel(*(x[lo:hi] for x in per_run), rows, rule, link, dynamics, control, int(burn_in), int(horizon), results)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", numba.NumbaPendingDeprecationWarning)  # numba's notice on list arguments
        _run_measured(kernel, run, R, N * (int(burn_in) + int(horizon)))
    if streams is not None:
        _set_pcg_states(streams, *gens)
    return (by_type, *out)


def sum_like_numpy(a) -> float:
    """The kernels' sum of a 1-d float64 array (numpy's ``a.sum()``, bit for bit)."""
    return float(_row_sum(np.ascontiguousarray(a, dtype=np.float64)))


def fill_standard_normal(generators, out) -> None:
    """``generators[r].standard_normal(out=out[r])`` for every run (same values, same states)."""
    if threads_for(len(generators) * out[0].size, len(generators)) > 1:
        with warnings.catch_warnings():  # numba's notice on list arguments (compile time only)
            warnings.simplefilter("ignore", numba.NumbaPendingDeprecationWarning)
            _fill_normal_runs(list(generators), out)
    else:
        for g, o in zip(generators, out):
            _fill_normal(g, o)


COMPILE_NOTE = (
    "matbp-envs: compiling numba kernels that are not in the cache yet ({where}); this happens "
    "once and takes about half a minute on an idle 2-core machine (longer on a busy one); later "
    "processes load them in under a second"
)

_CHECKED: set = set()  # the dispatchers whose cache was looked at in this process
_NOTED: list[bool] = []


def cold_cache(kernel) -> str | None:
    """The cache folder when ``kernel`` has no usable cached compile (a new install or changed
    sources); None when it has one, when the cache is off or numba's internals moved."""
    try:
        index = getattr(kernel._cache, "_cache_file", None)  # absent: caching off (MATBP_NO_KERNEL_CACHE)
        if index is None or kernel.overloads or index._load_index():
            return None
        return kernel._cache._cache_path
    except Exception:  # no note rather than a failure
        return None


def note_cold_cache(kernel) -> None:
    """One line on stderr, once per process, before a kernel compiles into an empty cache: the
    compile takes tens of seconds, and without a word the process would look hung."""
    if kernel in _CHECKED:
        return
    _CHECKED.add(kernel)
    if not _NOTED:
        where = cold_cache(kernel)
        if where is not None:
            _NOTED.append(True)
            print(COMPILE_NOTE.format(where=where), file=sys.stderr, flush=True)
