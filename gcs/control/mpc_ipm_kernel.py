"""The compiled core of gcs.control.mpc_ipm: a primal-dual interior-point method (Mehrotra's
predictor-corrector) for a batch of condensed MPC QPs, one after another, each

    min  1/2 u^T Qc u + c^T u + sum_a (1/2 pa_a z_a^2 + qa_a z_a)
    s.t. lo_r <= a_r . X(u) + cs_r z_s(r) + cz_r z_z(r) <= hi_r     (general rows r)
         alo_a <= z_a <= ahi_a                                       (auxiliary bounds)

where X(u) = T u + x_off are the stacked positions, velocities and inputs (the dynamics
eliminated), each row touches at most two d-blocks of X, one shared auxiliary s (a slack that
several rows of one block share) and one private auxiliary z (in that row alone: Theta, omega).

Why it is cheap: the auxiliaries are eliminated from every Newton system in closed form (a
private one changes its row's weight, a shared one adds a d x d term to its block), so the
system left is the inputs' alone (H*d = 30 unknowns in the campaign, against 240 variables and
585 rows of the sparse QP), formed blockwise and factorised once per iteration for both the
predictor and the corrector. Its answers are exact to the tolerances (no ADMM tail).

numba caches the compiled code beside this file; changing the file recompiles it.
"""

from __future__ import annotations

import numba
import numpy as np

# Status codes of ipm_batch.
SOLVED, MAX_ITER, FAILED = 0, 1, 2
_BIG = 1e19  # a bound at or beyond this is no bound
_STEP_TO_BOUNDARY = 0.99


@numba.njit(cache=True, error_model="numpy")
def _row_values(xv, z, blk, coef, s_idx, s_coef, z_idx, z_coef, d, out):
    for r in range(blk.shape[0]):
        acc = 0.0
        for b in range(2):
            c0 = blk[r, b]
            if c0 >= 0:
                for k in range(d):
                    acc += coef[r, b, k] * xv[c0 + k]
        if s_idx[r] >= 0:
            acc += s_coef[r] * z[s_idx[r]]
        if z_idx[r] >= 0:
            acc += z_coef[r] * z[z_idx[r]]
        out[r] = acc


@numba.njit(cache=True, error_model="numpy")
def _cholesky(m, lower):
    """lower lower^T = m (the lower triangle of m is read); False if m is not numerically
    positive definite (a QP without an answer drives its weights there)."""
    n = m.shape[0]
    for j in range(n):
        acc = m[j, j]
        for k in range(j):
            acc -= lower[j, k] * lower[j, k]
        if not acc > 0.0 or not np.isfinite(acc):
            return False
        ljj = np.sqrt(acc)
        lower[j, j] = ljj
        for i in range(j + 1, n):
            acc = m[i, j]
            for k in range(j):
                acc -= lower[i, k] * lower[j, k]
            lower[i, j] = acc / ljj
    return True


@numba.njit(cache=True, error_model="numpy")
def _cholesky_solve(lower, b, out):
    n = b.shape[0]
    for i in range(n):
        acc = b[i]
        for k in range(i):
            acc -= lower[i, k] * out[k]
        out[i] = acc / lower[i, i]
    for i in range(n - 1, -1, -1):
        acc = out[i]
        for k in range(i + 1, n):
            acc -= lower[k, i] * out[k]
        out[i] = acc / lower[i, i]


@numba.njit(cache=True, error_model="numpy")
def _side_step(t, dt, lam, dlam, alpha):
    """alpha shrunk so that t + alpha dt >= 0 and lam + alpha dlam >= 0."""
    if dt < 0.0 and -t / dt < alpha:
        alpha = -t / dt
    if dlam < 0.0 and -lam / dlam < alpha:
        alpha = -lam / dlam
    return alpha


@numba.njit(cache=True, error_model="numpy")
def _side_direction(w, resid, change, rc, t, lam, alpha, gap_terms):
    """One bound's multiplier and slack steps, given the change of its constrained value:
    (dlam, dt, alpha shrunk to keep both positive); gap_terms (3,) += the terms of the
    complementarity gap after a step alpha (constant, linear, quadratic in alpha)."""
    dlam = w * (change + resid) - rc / t
    dt = -(rc + t * dlam) / lam
    gap_terms[0] += t * lam
    gap_terms[1] += t * dlam + lam * dt
    gap_terms[2] += dt * dlam
    return dlam, dt, _side_step(t, dt, lam, dlam, alpha)


@numba.njit(cache=True, error_model="numpy")
def _solve_one(t_mat, qc, c_u, x_off, blk, coef, s_idx, s_coef, z_idx, z_coef, rlo, rhi, s_blk, pa, qa, alo, ahi,
               u, z, pairs, d, max_iter, eps_primal, eps_dual, eps_gap, lam_row, lam_aux):
    """One QP; u and z hold the start and receive the answer, lam_row / lam_aux the duals
    (upper minus lower). Returns (status, iterations). Each pass over the rows does all of an
    iteration's work that needs only that row, so a row is visited about seven times an iteration."""
    nu, nx = u.shape[0], t_mat.shape[0]
    nr, na = blk.shape[0], z.shape[0]
    hi_on, lo_on = rhi < _BIG, rlo > -_BIG
    ahi_on, alo_on = ahi < _BIG, alo > -_BIG
    count = 0
    for r in range(nr):
        count += int(hi_on[r]) + int(lo_on[r])
    for a in range(na):
        count += int(ahi_on[a]) + int(alo_on[a])
    # The rows with a bound (a row without is no constraint: an unused slot, or one screened out).
    act = np.flatnonzero(hi_on | lo_on)
    # Auxiliaries in no such row (solved by their own bounds and cost within the same steps), shared ones.
    in_row = np.zeros(na, dtype=np.bool_)
    for r in act:
        if z_idx[r] >= 0:
            in_row[z_idx[r]] = True
    free = np.flatnonzero(~in_row & (s_blk < 0))
    shared = np.flatnonzero(s_blk >= 0)
    xv = t_mat @ u + x_off
    g = np.empty(nr)
    _row_values(xv, z, blk, coef, s_idx, s_coef, z_idx, z_coef, d, g)
    # Start: slacks at least 1 (an infeasible start is fine), multipliers 1.
    t_hi, t_lo = np.ones(nr), np.ones(nr)
    l_hi, l_lo = np.zeros(nr), np.zeros(nr)
    ta_hi, ta_lo = np.ones(na), np.ones(na)
    la_hi, la_lo = np.zeros(na), np.zeros(na)
    for r in act:
        if hi_on[r]:
            t_hi[r] = max(rhi[r] - g[r], 1.0)
            l_hi[r] = 1.0
        if lo_on[r]:
            t_lo[r] = max(g[r] - rlo[r], 1.0)
            l_lo[r] = 1.0
    for a in range(na):
        if ahi_on[a]:
            ta_hi[a] = max(ahi[a] - z[a], 1.0)
            la_hi[a] = 1.0
        if alo_on[a]:
            ta_lo[a] = max(z[a] - alo[a], 1.0)
            la_lo[a] = 1.0
    r_hi, r_lo, ra_hi, ra_lo = np.zeros(nr), np.zeros(nr), np.zeros(na), np.zeros(na)
    r_dz = np.zeros(na)
    w_hi, w_lo, w_sum, w_row = np.zeros(nr), np.zeros(nr), np.zeros(nr), np.zeros(nr)
    wa_hi, wa_lo = np.zeros(na), np.zeros(na)
    h_aux = np.zeros(na)
    w_shared = np.zeros((na, d))  # a shared auxiliary's coupling to its block
    h_x = np.zeros((nx, nx))
    m_mat = np.zeros((nu, nu))
    lower = np.zeros((nu, nu))
    rc_hi, rc_lo = np.zeros(nr), np.zeros(nr)
    du, dz, dg = np.zeros(nu), np.zeros(na), np.zeros(nr)
    dl_hi, dl_lo, dt_hi, dt_lo = np.zeros(nr), np.zeros(nr), np.zeros(nr), np.zeros(nr)
    dla_hi, dla_lo, dta_hi, dta_lo = np.zeros(na), np.zeros(na), np.zeros(na), np.zeros(na)
    gx, b_u, b_z, rho = np.zeros(nx), np.zeros(nu), np.zeros(na), np.zeros(nr)
    status = MAX_ITER
    it = 0
    scale_dual = 1.0
    for k in range(nu):
        scale_dual = max(scale_dual, abs(c_u[k]))
    for a in range(na):
        scale_dual = max(scale_dual, abs(qa[a]))
    while True:
        # Rows, then auxiliaries: residuals, complementarity, weights.
        rp, gap = 0.0, 0.0
        for r in act:
            lam, wsum = 0.0, 0.0
            if hi_on[r]:
                r_hi[r] = g[r] + t_hi[r] - rhi[r]
                rp = max(rp, abs(r_hi[r]))
                gap += t_hi[r] * l_hi[r]
                w_hi[r] = l_hi[r] / t_hi[r]
                lam += l_hi[r]
                wsum += w_hi[r]
            if lo_on[r]:
                r_lo[r] = -g[r] + t_lo[r] + rlo[r]
                rp = max(rp, abs(r_lo[r]))
                gap += t_lo[r] * l_lo[r]
                w_lo[r] = l_lo[r] / t_lo[r]
                lam -= l_lo[r]
                wsum += w_lo[r]
            lam_row[r], w_sum[r] = lam, wsum
        for a in range(na):
            h = pa[a]
            r_dz[a] = pa[a] * z[a] + qa[a]
            if ahi_on[a]:
                ra_hi[a] = z[a] + ta_hi[a] - ahi[a]
                rp = max(rp, abs(ra_hi[a]))
                gap += ta_hi[a] * la_hi[a]
                wa_hi[a] = la_hi[a] / ta_hi[a]
                h += wa_hi[a]
                r_dz[a] += la_hi[a]
            if alo_on[a]:
                ra_lo[a] = -z[a] + ta_lo[a] + alo[a]
                rp = max(rp, abs(ra_lo[a]))
                gap += ta_lo[a] * la_lo[a]
                wa_lo[a] = la_lo[a] / ta_lo[a]
                h += wa_lo[a]
                r_dz[a] -= la_lo[a]
            h_aux[a] = h
        mu = gap / max(count, 1)
        # Rows: the dual residual's terms, and the Newton matrix's with the auxiliaries eliminated
        # (a private one scales its row's weight; a shared one is taken out of its block below).
        gx[:] = 0.0
        h_x[:] = 0.0
        w_shared[:] = 0.0
        for r in act:
            lam = lam_row[r]
            si, zi = s_idx[r], z_idx[r]
            wr = w_sum[r]
            if zi >= 0:
                e = z_coef[r]
                r_dz[zi] += e * lam
                h0 = h_aux[zi]
                h_aux[zi] = h0 + wr * e * e
                wr = wr * h0 / h_aux[zi]
            w_row[r] = wr
            if si >= 0:
                cs = s_coef[r]
                r_dz[si] += cs * lam
                h_aux[si] += wr * cs * cs
                c0 = blk[r, 0]
                for k in range(d):
                    w_shared[si, k] += wr * cs * coef[r, 0, k]
            for b1 in range(2):
                c1 = blk[r, b1]
                if c1 < 0:
                    continue
                for k in range(d):
                    gx[c1 + k] += lam * coef[r, b1, k]
                if wr == 0.0:
                    continue
                for b2 in range(2):
                    c2 = blk[r, b2]
                    if c2 < 0:
                        continue
                    for i in range(d):
                        wi = wr * coef[r, b1, i]
                        for j in range(d):
                            h_x[c1 + i, c2 + j] += wi * coef[r, b2, j]
        r_du = qc @ u + c_u + t_mat.T @ gx
        rd = 0.0
        for k in range(nu):
            rd = max(rd, abs(r_du[k]))
        for a in range(na):
            rd = max(rd, abs(r_dz[a]))
        if rp <= eps_primal and rd <= eps_dual * scale_dual and mu <= eps_gap:
            status = SOLVED
            break
        if it >= max_iter:
            break
        it += 1
        for a in shared:
            c0 = s_blk[a]
            for i in range(d):
                for j in range(d):
                    h_x[c0 + i, c0 + j] -= w_shared[a, i] * w_shared[a, j] / h_aux[a]
        m_mat[:, :] = qc
        for pi in range(pairs.shape[0]):  # T_a^T H_ab T_b over the X blocks that rows couple
            i0, i1, j0, j1, identity = pairs[pi, 0], pairs[pi, 1], pairs[pi, 2], pairs[pi, 3], pairs[pi, 4]
            if identity:  # both blocks are the inputs themselves
                m_mat += h_x[i0:i1, j0:j1]
            else:
                block = np.ascontiguousarray(h_x[i0:i1, j0:j1])
                m_mat += t_mat[i0:i1].T @ (block @ t_mat[j0:j1])
        for k in range(nu):
            m_mat[k, k] += 1e-9
        if not _cholesky(m_mat, lower):
            status = FAILED
            break
        # Predictor (sigma 0), then the corrector on the same factorisation.
        alpha = 1.0
        target = 0.0
        gap_terms = np.zeros(3)  # gap after a step alpha: [0] + alpha [1] + alpha^2 [2]
        for phase in range(2):
            if phase == 1:
                gap_aff = gap_terms[0] + alpha * gap_terms[1] + alpha * alpha * gap_terms[2]
                target = (gap_aff / max(gap, 1e-300)) ** 3 * mu
            # Auxiliaries: their right-hand sides -r_d - (W r - rc / t) over their bounds.
            for a in range(na):
                bz = -r_dz[a]
                if ahi_on[a]:
                    rc = ta_hi[a] * la_hi[a]
                    if phase == 1:
                        rc += dta_hi[a] * dla_hi[a] - target
                    bz -= wa_hi[a] * ra_hi[a] - rc / ta_hi[a]
                    dta_hi[a] = rc  # kept for the step below
                if alo_on[a]:
                    rc = ta_lo[a] * la_lo[a]
                    if phase == 1:
                        rc += dta_lo[a] * dla_lo[a] - target
                    bz += wa_lo[a] * ra_lo[a] - rc / ta_lo[a]
                    dta_lo[a] = rc
                b_z[a] = bz
            # Rows: theirs, then the private auxiliary eliminated into the row's other entries.
            gx[:] = 0.0
            for r in act:
                rho_r = 0.0
                if hi_on[r]:
                    rc = t_hi[r] * l_hi[r]
                    if phase == 1:
                        rc += dt_hi[r] * dl_hi[r] - target
                    rc_hi[r] = rc
                    rho_r += w_hi[r] * r_hi[r] - rc / t_hi[r]
                if lo_on[r]:
                    rc = t_lo[r] * l_lo[r]
                    if phase == 1:
                        rc += dt_lo[r] * dl_lo[r] - target
                    rc_lo[r] = rc
                    rho_r -= w_lo[r] * r_lo[r] - rc / t_lo[r]
                si, zi = s_idx[r], z_idx[r]
                if zi >= 0:
                    b_z[zi] -= z_coef[r] * rho_r
                    rho_r += w_sum[r] * z_coef[r] / h_aux[zi] * b_z[zi]
                if si >= 0:
                    b_z[si] -= s_coef[r] * rho_r
                rho[r] = rho_r
                for b in range(2):
                    c0 = blk[r, b]
                    if c0 >= 0:
                        for k in range(d):
                            gx[c0 + k] += rho_r * coef[r, b, k]
            for a in shared:
                c0 = s_blk[a]
                for k in range(d):
                    gx[c0 + k] += w_shared[a, k] * b_z[a] / h_aux[a]
            b_u[:] = -r_du - t_mat.T @ gx
            _cholesky_solve(lower, b_u, du)
            dx = t_mat @ du
            for a in shared:
                c0 = s_blk[a]
                acc = b_z[a]
                for k in range(d):
                    acc -= w_shared[a, k] * dx[c0 + k]
                dz[a] = acc / h_aux[a]
            for a in free:
                dz[a] = b_z[a] / h_aux[a]
            # Rows: their change, the private auxiliary's, the multipliers' and slacks' steps.
            alpha = 1.0
            gap_terms[:] = 0.0
            for r in act:
                acc = 0.0
                for b in range(2):
                    c0 = blk[r, b]
                    if c0 >= 0:
                        for k in range(d):
                            acc += coef[r, b, k] * dx[c0 + k]
                si, zi = s_idx[r], z_idx[r]
                if si >= 0:
                    acc += s_coef[r] * dz[si]
                if zi >= 0:
                    dz[zi] = (b_z[zi] - w_sum[r] * z_coef[r] * acc) / h_aux[zi]
                    acc += z_coef[r] * dz[zi]
                dg[r] = acc
                if hi_on[r]:
                    dl_hi[r], dt_hi[r], alpha = _side_direction(w_hi[r], r_hi[r], acc, rc_hi[r], t_hi[r], l_hi[r],
                                                                alpha, gap_terms)
                if lo_on[r]:
                    dl_lo[r], dt_lo[r], alpha = _side_direction(w_lo[r], r_lo[r], -acc, rc_lo[r], t_lo[r], l_lo[r],
                                                                alpha, gap_terms)
            for a in range(na):  # dta_* hold the bounds' rc (set above)
                if ahi_on[a]:
                    dla_hi[a], dta_hi[a], alpha = _side_direction(wa_hi[a], ra_hi[a], dz[a], dta_hi[a], ta_hi[a],
                                                                  la_hi[a], alpha, gap_terms)
                if alo_on[a]:
                    dla_lo[a], dta_lo[a], alpha = _side_direction(wa_lo[a], ra_lo[a], -dz[a], dta_lo[a], ta_lo[a],
                                                                  la_lo[a], alpha, gap_terms)
        step = min(1.0, _STEP_TO_BOUNDARY * alpha)
        for k in range(nu):
            u[k] += step * du[k]
        for r in act:
            g[r] += step * dg[r]
            if hi_on[r]:
                t_hi[r] += step * dt_hi[r]
                l_hi[r] += step * dl_hi[r]
            if lo_on[r]:
                t_lo[r] += step * dt_lo[r]
                l_lo[r] += step * dl_lo[r]
        for a in range(na):
            z[a] += step * dz[a]
            if ahi_on[a]:
                ta_hi[a] += step * dta_hi[a]
                la_hi[a] += step * dla_hi[a]
            if alo_on[a]:
                ta_lo[a] += step * dta_lo[a]
                la_lo[a] += step * dla_lo[a]
        if not np.all(np.isfinite(u)):
            status = FAILED
            break
    for r in act:
        lam_row[r] = l_hi[r] - l_lo[r]
    for a in range(na):
        lam_aux[a] = la_hi[a] - la_lo[a]
    return status, it


@numba.njit(cache=True, error_model="numpy")
def ipm_batch(t_mat, qc, c_u, x_off, blk, coef, s_idx, s_coef, z_idx, z_coef, rlo, rhi, s_blk, pa, qa, alo, ahi,
              u, z, pairs, d, max_iter, eps_primal, eps_dual, eps_gap, lam_row, lam_aux, status, iterations):
    """Solves the QPs of a batch one after another (per-QP arrays have a leading batch axis;
    t_mat, qc, blk, s_idx, z_idx, s_blk, pa and pairs are shared)."""
    for i in range(u.shape[0]):
        st, it = _solve_one(t_mat, qc, c_u[i], x_off[i], blk, coef[i], s_idx, s_coef[i], z_idx, z_coef[i], rlo[i],
                            rhi[i], s_blk, pa, qa[i], alo[i], ahi[i], u[i], z[i], pairs, d, max_iter, eps_primal,
                            eps_dual, eps_gap, lam_row[i], lam_aux[i])
        status[i] = st
        iterations[i] = it
