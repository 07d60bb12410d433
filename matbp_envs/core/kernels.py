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

import os
import sys
import warnings

import numpy as np

try:
    import numba
    from numba import njit, prange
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
    "SCORE_KINDS",
    "scheduling_rollout",
    "game_rollout",
    "COMPILE_NOTE",
    "cold_cache",
    "note_cold_cache",
]

# The loop over runs goes to numba's threads from this many agent-slots per call, and only when
# MATBP_PARALLEL=1: on a machine whose cores are busy with other work the threads' waiting costs
# more than they gain, so the serial loop is the default.
PARALLEL_MIN = 1 << 14 if os.environ.get("MATBP_PARALLEL") == "1" else 1 << 62


if AVAILABLE:
    # cache=True keeps compiled kernels on disk (__pycache__ or NUMBA_CACHE_DIR) across processes
    _jit = dict(cache=not os.environ.get("MATBP_NO_KERNEL_CACHE"), nogil=True)
    _U = np.uint64

    @njit(**_jit)
    def _block_sum(a, lo, n):
        """numpy's pairwise sum of a block of n <= 128 values (8 accumulators)."""
        if n < 8:
            res = 0.0
            for i in range(lo, lo + n):
                res += a[i]
            return res
        r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
        r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
        i = 8
        stop = n - n % 8
        while i < stop:
            j = lo + i
            r0 += a[j]
            r1 += a[j + 1]
            r2 += a[j + 2]
            r3 += a[j + 3]
            r4 += a[j + 4]
            r5 += a[j + 5]
            r6 += a[j + 6]
            r7 += a[j + 7]
            i += 8
        res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
        while i < n:
            res += a[lo + i]
            i += 1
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
    def _schedule_row(
        age,
        scores,
        sbits,
        raw,
        capacity,
        age_bits,
        threshold,
        max_age,
        flat_cost,
        offset,
        with_cost,
        next_age,
        sent,
        delivered,
        cost_row,
        key,
        work,
        counts,
    ):
        """One run's slot; counts = (requests, attempts, deliveries, saturated); work: 2N scratch."""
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
            d = s & ((raw[i] & _U(0xFFFFFFFF)) >= threshold[i])
            delivered[i] = d
            attempts += s
            deliveries += d
            a1 = min(a + 1, max_age) * (1 - d)
            next_age[i] = a1
            saturated += a1 == max_age
        counts[0] = n_req
        counts[1] = attempts
        counts[2] = deliveries
        counts[3] = saturated
        return _row_sum(cost_row) / n if with_cost else 0.0

    @njit(**_jit)
    def _schedule_serial(
        age,
        scores,
        sbits,
        raw,
        capacity,
        age_bits,
        threshold,
        max_age,
        flat_cost,
        offset,
        with_cost,
        next_age,
        sent,
        delivered,
        costs,
        counts,
        cost_rows,
        keys,
        work,
    ):
        for r in range(age.shape[0]):
            costs[r] = _schedule_row(
                age[r],
                scores[r],
                sbits[r],
                raw[r],
                capacity,
                age_bits,
                threshold,
                max_age,
                flat_cost,
                offset,
                with_cost,
                next_age[r],
                sent[r],
                delivered[r],
                cost_rows[r],
                keys[r],
                work[r],
                counts[r],
            )

    @njit(parallel=True, **_jit)
    def _schedule_parallel(
        age,
        scores,
        sbits,
        raw,
        capacity,
        age_bits,
        threshold,
        max_age,
        flat_cost,
        offset,
        with_cost,
        next_age,
        sent,
        delivered,
        costs,
        counts,
        cost_rows,
        keys,
        work,
    ):
        for r in prange(age.shape[0]):
            costs[r] = _schedule_row(
                age[r],
                scores[r],
                sbits[r],
                raw[r],
                capacity,
                age_bits,
                threshold,
                max_age,
                flat_cost,
                offset,
                with_cost,
                next_age[r],
                sent[r],
                delivered[r],
                cost_rows[r],
                keys[r],
                work[r],
                counts[r],
            )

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

    @njit(**_jit)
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

    @njit(**_jit)
    def _rule_scores(kind, age, sbg, raw_s, table, toffset, kappa, eta_int, randomised, idle, rr_cap, pointer, sc):
        """One run's reference scores for one slot (kinds as in SCORE_KINDS); returns the
        round-robin pointer of the next slot."""
        n = age.size
        one = np.float32(1.0)
        if kind == 0:  # table by type and AoI
            for i in range(n):
                sc[i] = table[toffset[i] + age[i]]
        elif kind == 1:  # thresholds, randomised at the boundary
            if randomised:
                for i in range(n):
                    raw_s[i] = next_uint64(sbg)
                for i in range(n):
                    a, k = age[i], kappa[i]
                    sc[i] = one if a > k or (a == k and (raw_s[i] >> _U(11)) < eta_int[i]) else idle
            else:
                for i in range(n):
                    sc[i] = one if age[i] >= kappa[i] else idle
        elif kind == 2:  # uniform random
            for i in range(n):
                sc[i] = np.float32((next_uint64(sbg) >> _U(40)) + _U(1)) * np.float32(2.0**-24)
        else:  # round robin
            for i in range(n):
                sc[i] = one if (i - pointer) % n < rr_cap else -one
            pointer = (pointer + rr_cap) % n
        return pointer

    @njit(parallel=True, **_jit)
    def _scheduling_rollout(
        chan,
        sgens,
        age0,
        kind,
        table,
        toffset,
        kappa,
        eta_int,
        randomised,
        idle,
        rr_cap,
        capacity,
        age_bits,
        threshold,
        max_age,
        flat_cost,
        offset,
        burn_in,
        horizon,
        total_cost,
        total_attempts,
        max_attempts,
        saturated,
    ):
        R, N = age0.shape
        for r in prange(R):
            rr = np.int64(r)
            cbg = chan[rr].bit_generator
            sbg = sgens[rr].bit_generator
            age = age0[rr]
            sc = np.empty(N, np.float32)
            sb = sc.view(np.uint32)
            raw = np.empty(N, np.uint64)
            raw_s = np.empty(N, np.uint64)
            sent = np.empty(N, np.bool_)
            delivered = np.empty(N, np.bool_)
            cost_row = np.empty(N)
            key = np.empty(N, np.uint64)
            work = np.empty(2 * N, np.uint64)
            counts = np.zeros(4, np.int64)
            pointer = 0
            tc, ta, mx, sat = 0.0, 0.0, 0, 0
            for k in range(burn_in + horizon):
                pointer = _rule_scores(
                    kind, age, sbg, raw_s, table, toffset, kappa, eta_int, randomised, idle, rr_cap, pointer, sc
                )
                for i in range(N):
                    raw[i] = next_uint64(cbg)
                c = _schedule_row(
                    age,
                    sc,
                    sb,
                    raw,
                    capacity,
                    age_bits,
                    threshold,
                    max_age,
                    flat_cost,
                    offset,
                    True,
                    age,
                    sent,
                    delivered,
                    cost_row,
                    key,
                    work,
                    counts,
                )
                if k >= burn_in:
                    tc += c
                    ta += counts[1]
                mx = max(mx, counts[1])
                sat += counts[3]
            total_cost[rr] = tc
            total_attempts[rr] = ta
            max_attempts[rr] = mx
            saturated[rr] = sat

    @njit(**_jit)
    def _scalar_game_slot(X, Z, U, delivered, cost, rng, a, b, q, r, sw, g, off, zero, use_b, advance, bound, normals):
        """The game's slot after the scheduling, for scalar types: decoder, control, noise, cost
        and dynamics (each agent's arithmetic as the reference's). X, Z, U, off, normals: (N,).
        The normals are drawn first, in agent order: a loop without calls compiles to vector code."""
        N = X.shape[0]
        for i in range(N):
            normals[i] = rng.standard_normal()
        mean = _row_sum(X) / N
        for i in range(N):
            x = X[i]
            z = Z[i]
            if advance:
                z = z * a[i]
                if use_b:
                    z += U[i] * b[i]
                z = _clip(z, bound)
            z = x if delivered[i] else z
            Z[i] = z
            if zero:
                u = 0.0
            else:
                u = z * g[i]
                u += off[i]
                u = -u
            U[i] = u
            w = normals[i] * sw[i]
            d = x - mean
            c = d * d
            c *= q[i]
            c += (u * u) * r[i]
            cost[i] = c
            x = x * a[i]
            x += u * b[i]
            x += w
            X[i] = _clip(x, bound)

    @njit(parallel=True, **_jit)
    def _game_rollout(
        chan,
        sgens,
        noise,
        X,
        Z,
        U,
        age0,
        kind,
        table,
        toffset,
        kappa,
        eta_int,
        randomised,
        idle,
        rr_cap,
        capacity,
        age_bits,
        threshold,
        max_age,
        a,
        b,
        qm,
        rm,
        sw,
        terms_a,
        terms_b,
        terms_q,
        terms_r,
        terms_w,
        scalar,
        use_b,
        bound,
        ctl_zero,
        gain,
        offsets,
        type_index,
        type_start,
        burn_in,
        horizon,
        by_type,
        attempts,
        deliveries,
        max_attempts,
    ):
        R, N = age0.shape
        n, m = X.shape[2], U.shape[2]
        n_types = type_start.size - 1
        no_cost = np.empty(1)
        no_offset = np.zeros(N, np.int64)
        # scalar types: per-agent coefficients as vectors
        a1, b1, q1, r1, w1 = (
            a[:, 0, 0].copy(),
            b[:, 0, 0].copy(),
            qm[:, 0, 0].copy(),
            rm[:, 0, 0].copy(),
            sw[:, 0, 0].copy(),
        )
        g1 = np.empty(N)
        last = offsets.shape[0] - 1  # the zero controller has no offsets
        for i in range(N):
            g1[i] = gain[type_index[i], 0, 0]
        for r in prange(R):
            rr = np.int64(r)
            cbg = chan[rr].bit_generator
            sbg = sgens[rr].bit_generator
            nrng = noise[rr]
            age, Xr, Zr, Ur = age0[rr], X[rr], Z[rr], U[rr]
            sc = np.empty(N, np.float32)
            sb = sc.view(np.uint32)
            raw = np.empty(N, np.uint64)
            raw_s = np.empty(N, np.uint64)
            sent = np.empty(N, np.bool_)
            delivered = np.empty(N, np.bool_)
            cost_row = np.empty(N)
            key = np.empty(N, np.uint64)
            work = np.empty(2 * N, np.uint64)
            counts = np.zeros(4, np.int64)
            w = np.empty((N, n))
            z = np.empty(n)
            normals = np.empty(N)
            off_i = np.zeros(N)  # this slot's control offset, agent by agent
            pointer = 0
            att, dlv, mx = 0.0, 0.0, 0
            for k in range(burn_in + horizon):
                pointer = _rule_scores(
                    kind, age, sbg, raw_s, table, toffset, kappa, eta_int, randomised, idle, rr_cap, pointer, sc
                )
                for i in range(N):
                    raw[i] = next_uint64(cbg)
                _schedule_row(
                    age,
                    sc,
                    sb,
                    raw,
                    capacity,
                    age_bits,
                    threshold,
                    max_age,
                    no_cost,
                    no_offset,
                    False,
                    age,
                    sent,
                    delivered,
                    no_cost,
                    key,
                    work,
                    counts,
                )
                if scalar:
                    kk = min(k, last)
                    for i in range(N):
                        off_i[i] = offsets[kk, type_index[i], 0]
                    _scalar_game_slot(
                        Xr.reshape(N),
                        Zr.reshape(N),
                        Ur.reshape(N),
                        delivered,
                        cost_row,
                        nrng,
                        a1,
                        b1,
                        q1,
                        r1,
                        w1,
                        g1,
                        off_i,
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
                            z[p] = nrng.standard_normal()
                        if scalar:
                            w[i, 0] = z[0] * sw[i, 0, 0]
                        else:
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
                        by_type[rr, t] += 0.0 + _pairwise(cost_row, lo, type_start[t + 1] - lo)
                    att += counts[1]
                    dlv += counts[2]
                mx = max(mx, counts[1])
            attempts[rr] = att
            deliveries[rr] = dlv
            max_attempts[rr] = mx


def _pick(serial, parallel, work: int):
    return parallel if work >= PARALLEL_MIN else serial


def scheduling_slot(
    age, scores, raw, capacity, age_bits, threshold, max_age, flat_cost, offset, with_cost, scratch=None
):
    """The compiled :meth:`SchedulingModel.step <matbp_envs.core.scheduling.SchedulingModel.step>`
    body: returns (next_age, sent, delivered, costs or None, counts (R, 4)).

    ``threshold``: the erasure threshold of every agent, uint64 (N,); ``scratch``: a dict that
    keeps the work arrays between calls (None: fresh ones).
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
    kernel = _pick(_schedule_serial, _schedule_parallel, R * N)
    note_cold_cache(kernel)
    kernel(
        age,
        scores,
        scores.view(np.uint32),
        raw,
        -1 if capacity is None else capacity,
        age_bits,
        threshold,
        max_age,
        flat_cost,
        offset,
        with_cost,
        next_age,
        sent,
        delivered,
        costs,
        counts,
        *work,
    )
    return next_age, sent, delivered, (costs if with_cost else None), counts


def consensus_observe(Z, X, U_prev, delivered, coefs, advance, bound):
    """Z_k = A Z_{k-1} + B U_{k-1} (if ``advance``), saturated; then Z = X where delivered."""
    kernel = _pick(_observe_serial, _observe_parallel, Z.size)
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
    kernel = _pick(_apply_serial, _apply_parallel, X.size)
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


def _generators(gens) -> list:
    # a plain (reflected) list: a typed List would compile its methods in every process
    return list(gens)


def scheduling_rollout(
    rule, channel_rngs, scheduler_rngs, age, capacity, age_bits, threshold, max_age, flat_cost, offset, burn_in, horizon
):
    """Every slot of every run in one call; ``age`` (R, N) advances in place.

    Returns per run: the summed slot costs and attempts after the burn-in, the most attempts in
    a slot and the agent-slots at the AoI cap (over every slot).
    """
    R, N = age.shape
    out = (np.zeros(R), np.zeros(R), np.zeros(R, np.int64), np.zeros(R, np.int64))
    note_cold_cache(_scheduling_rollout)
    with warnings.catch_warnings():  # numba's notice on list arguments
        warnings.simplefilter("ignore", numba.NumbaPendingDeprecationWarning)
        _scheduling_rollout(
            _generators(channel_rngs),
            _generators(scheduler_rngs),
            age,
            *_rule_args(rule, N),
            -1 if capacity is None else int(capacity),
            int(age_bits),
            np.ascontiguousarray(np.broadcast_to(threshold, (N,)), dtype=np.uint64),
            int(max_age),
            flat_cost,
            offset,
            int(burn_in),
            int(horizon),
            *out,
        )
    return out


def game_rollout(
    rule,
    feedback,
    state,
    capacity,
    age_bits,
    threshold,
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
    by_type = np.zeros((R, type_start.size - 1))
    out = (np.zeros(R), np.zeros(R), np.zeros(R, np.int64))
    note_cold_cache(_game_rollout)
    with warnings.catch_warnings():  # numba's notice on list arguments
        warnings.simplefilter("ignore", numba.NumbaPendingDeprecationWarning)
        _game_rollout(
            _generators(state.channel_rngs),
            _generators(state.scheduler_rngs),
            _generators(state.noise_rngs),
            state.X,
            state.Z,
            state.U_prev,
            state.age,
            *_rule_args(rule, N),
            -1 if capacity is None else int(capacity),
            int(age_bits),
            np.ascontiguousarray(np.broadcast_to(threshold, (N,)), dtype=np.uint64),
            int(max_age),
            coefs["A"],
            coefs["B"],
            coefs["Q"],
            coefs["R"],
            coefs["W"],
            coefs["terms_A"],
            coefs["terms_B"],
            coefs["terms_Q"],
            coefs["terms_R"],
            coefs["terms_W"],
            coefs["scalar"],
            coefs["use_B"],
            float(bound),
            feedback.kind == "zero",
            np.ascontiguousarray(feedback.gain, dtype=np.float64),
            np.ascontiguousarray(feedback.offsets, dtype=np.float64),
            np.ascontiguousarray(type_index, dtype=np.int64),
            np.ascontiguousarray(type_start, dtype=np.int64),
            int(burn_in),
            int(horizon),
            by_type,
            *out,
        )
    return (by_type, *out)


def sum_like_numpy(a) -> float:
    """The kernels' sum of a 1-d float64 array (numpy's ``a.sum()``, bit for bit)."""
    return float(_row_sum(np.ascontiguousarray(a, dtype=np.float64)))


def fill_standard_normal(generators, out) -> None:
    """``generators[r].standard_normal(out=out[r])`` for every run (same values, same states)."""
    if len(generators) * out[0].size >= PARALLEL_MIN and len(generators) > 1:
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
