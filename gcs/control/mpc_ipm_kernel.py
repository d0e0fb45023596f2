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
def _scatter_rows(w, blk, coef, d, out):
    """out (X space) += sum_r w_r a_r."""
    for r in range(blk.shape[0]):
        wr = w[r]
        if wr != 0.0:
            for b in range(2):
                c0 = blk[r, b]
                if c0 >= 0:
                    for k in range(d):
                        out[c0 + k] += wr * coef[r, b, k]


@numba.njit(cache=True, error_model="numpy")
def _max_step(t, dt, on):
    """Largest alpha <= 1 keeping t + alpha dt >= 0 where on."""
    alpha = 1.0
    for i in range(t.shape[0]):
        if on[i] and dt[i] < 0.0:
            a = -t[i] / dt[i]
            if a < alpha:
                alpha = a
    return alpha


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
def _solve_one(t_mat, qc, c_u, x_off, blk, coef, s_idx, s_coef, z_idx, z_coef, rlo, rhi, s_blk, pa, qa, alo, ahi,
               u, z, pairs, d, max_iter, eps_primal, eps_dual, eps_gap, lam_row, lam_aux):
    """One QP; u and z hold the start and receive the answer, lam_row / lam_aux the duals
    (upper minus lower). Returns (status, iterations)."""
    nu, nx = u.shape[0], t_mat.shape[0]
    nr, na = blk.shape[0], z.shape[0]
    hi_on, lo_on = rhi < _BIG, rlo > -_BIG
    ahi_on, alo_on = ahi < _BIG, alo > -_BIG
    count = 0
    for r in range(nr):
        count += int(hi_on[r]) + int(lo_on[r])
    for a in range(na):
        count += int(ahi_on[a]) + int(alo_on[a])
    # Which rows a private auxiliary sits in (-1: none).
    z_row = np.full(na, -1)
    for r in range(nr):
        if z_idx[r] >= 0:
            z_row[z_idx[r]] = r
    xv = t_mat @ u + x_off
    g = np.empty(nr)
    _row_values(xv, z, blk, coef, s_idx, s_coef, z_idx, z_coef, d, g)
    # Start: slacks at least 1 (an infeasible start is fine), multipliers 1.
    t_hi, t_lo = np.ones(nr), np.ones(nr)
    l_hi, l_lo = np.zeros(nr), np.zeros(nr)
    ta_hi, ta_lo = np.ones(na), np.ones(na)
    la_hi, la_lo = np.zeros(na), np.zeros(na)
    for r in range(nr):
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
    r_du, r_dz = np.zeros(nu), np.zeros(na)
    w_hi, w_lo, wa_hi, wa_lo = np.zeros(nr), np.zeros(nr), np.zeros(na), np.zeros(na)
    w_row = np.zeros(nr)  # row weight once its private auxiliary is eliminated
    h_aux = np.zeros(na)
    w_shared = np.zeros((na, d))  # a shared auxiliary's coupling to its block
    h_x = np.zeros((nx, nx))
    m_mat = np.zeros((nu, nu))
    rc_hi, rc_lo, rca_hi, rca_lo = np.zeros(nr), np.zeros(nr), np.zeros(na), np.zeros(na)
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
    while it < max_iter:
        # Residuals.
        rp = 0.0
        for r in range(nr):
            if hi_on[r]:
                r_hi[r] = g[r] + t_hi[r] - rhi[r]
                rp = max(rp, abs(r_hi[r]))
            if lo_on[r]:
                r_lo[r] = -g[r] + t_lo[r] + rlo[r]
                rp = max(rp, abs(r_lo[r]))
        for a in range(na):
            if ahi_on[a]:
                ra_hi[a] = z[a] + ta_hi[a] - ahi[a]
                rp = max(rp, abs(ra_hi[a]))
            if alo_on[a]:
                ra_lo[a] = -z[a] + ta_lo[a] + alo[a]
                rp = max(rp, abs(ra_lo[a]))
        for r in range(nr):
            lam_row[r] = l_hi[r] - l_lo[r]
        gx[:] = 0.0
        _scatter_rows(lam_row, blk, coef, d, gx)
        r_du[:] = qc @ u + c_u + t_mat.T @ gx
        for a in range(na):
            r_dz[a] = pa[a] * z[a] + qa[a] + la_hi[a] - la_lo[a]
        for r in range(nr):
            if s_idx[r] >= 0:
                r_dz[s_idx[r]] += s_coef[r] * lam_row[r]
            if z_idx[r] >= 0:
                r_dz[z_idx[r]] += z_coef[r] * lam_row[r]
        rd = 0.0
        for k in range(nu):
            rd = max(rd, abs(r_du[k]))
        for a in range(na):
            rd = max(rd, abs(r_dz[a]))
        gap = 0.0
        for r in range(nr):
            gap += t_hi[r] * l_hi[r] + t_lo[r] * l_lo[r]
        for a in range(na):
            gap += ta_hi[a] * la_hi[a] + ta_lo[a] * la_lo[a]
        mu = gap / max(count, 1)
        if rp <= eps_primal and rd <= eps_dual * scale_dual and mu <= eps_gap:
            status = SOLVED
            break
        it += 1
        # The Newton matrix, auxiliaries eliminated.
        for r in range(nr):
            w_hi[r] = l_hi[r] / t_hi[r] if hi_on[r] else 0.0
            w_lo[r] = l_lo[r] / t_lo[r] if lo_on[r] else 0.0
        for a in range(na):
            wa_hi[a] = la_hi[a] / ta_hi[a] if ahi_on[a] else 0.0
            wa_lo[a] = la_lo[a] / ta_lo[a] if alo_on[a] else 0.0
            h_aux[a] = pa[a] + wa_hi[a] + wa_lo[a]
        for r in range(nr):
            wr = w_hi[r] + w_lo[r]
            zi = z_idx[r]
            if zi >= 0:
                e = z_coef[r]
                h_aux[zi] += wr * e * e
                w_row[r] = wr * (h_aux[zi] - wr * e * e) / h_aux[zi]
            else:
                w_row[r] = wr
        w_shared[:] = 0.0
        for r in range(nr):
            si = s_idx[r]
            if si >= 0:
                cs = s_coef[r]
                h_aux[si] += w_row[r] * cs * cs
                c0 = blk[r, 0]
                for k in range(d):
                    w_shared[si, k] += w_row[r] * cs * coef[r, 0, k]
        h_x[:] = 0.0
        for r in range(nr):
            wr = w_row[r]
            if wr == 0.0:
                continue
            for b1 in range(2):
                c1 = blk[r, b1]
                if c1 < 0:
                    continue
                for b2 in range(2):
                    c2 = blk[r, b2]
                    if c2 < 0:
                        continue
                    for i in range(d):
                        wi = wr * coef[r, b1, i]
                        for j in range(d):
                            h_x[c1 + i, c2 + j] += wi * coef[r, b2, j]
        for a in range(na):
            c0 = s_blk[a]
            if c0 >= 0:
                for i in range(d):
                    for j in range(d):
                        h_x[c0 + i, c0 + j] -= w_shared[a, i] * w_shared[a, j] / h_aux[a]
        m_mat[:, :] = qc
        for pa_ in range(pairs.shape[0]):  # T_a^T H_ab T_b over the X blocks that rows couple
            i0, i1, j0, j1 = pairs[pa_, 0], pairs[pa_, 1], pairs[pa_, 2], pairs[pa_, 3]
            block = np.ascontiguousarray(h_x[i0:i1, j0:j1])
            m_mat += t_mat[i0:i1].T @ (block @ t_mat[j0:j1])
        for k in range(nu):
            m_mat[k, k] += 1e-9
        lower = np.linalg.cholesky(m_mat)
        # Predictor (sigma 0), then the corrector on the same factorisation.
        alpha = 0.0
        for phase in range(2):
            if phase == 0:
                for r in range(nr):
                    rc_hi[r] = t_hi[r] * l_hi[r]
                    rc_lo[r] = t_lo[r] * l_lo[r]
                for a in range(na):
                    rca_hi[a] = ta_hi[a] * la_hi[a]
                    rca_lo[a] = ta_lo[a] * la_lo[a]
            else:
                gap_aff = 0.0
                for r in range(nr):
                    if hi_on[r]:
                        gap_aff += (t_hi[r] + alpha * dt_hi[r]) * (l_hi[r] + alpha * dl_hi[r])
                    if lo_on[r]:
                        gap_aff += (t_lo[r] + alpha * dt_lo[r]) * (l_lo[r] + alpha * dl_lo[r])
                for a in range(na):
                    if ahi_on[a]:
                        gap_aff += (ta_hi[a] + alpha * dta_hi[a]) * (la_hi[a] + alpha * dla_hi[a])
                    if alo_on[a]:
                        gap_aff += (ta_lo[a] + alpha * dta_lo[a]) * (la_lo[a] + alpha * dla_lo[a])
                sigma = (gap_aff / max(gap, 1e-300)) ** 3
                target = sigma * mu
                for r in range(nr):
                    rc_hi[r] = t_hi[r] * l_hi[r] + dt_hi[r] * dl_hi[r] - target if hi_on[r] else 0.0
                    rc_lo[r] = t_lo[r] * l_lo[r] + dt_lo[r] * dl_lo[r] - target if lo_on[r] else 0.0
                for a in range(na):
                    rca_hi[a] = ta_hi[a] * la_hi[a] + dta_hi[a] * dla_hi[a] - target if ahi_on[a] else 0.0
                    rca_lo[a] = ta_lo[a] * la_lo[a] + dta_lo[a] * dla_lo[a] - target if alo_on[a] else 0.0
            # Right-hand side: -r_d - G^T (W r - rc / t), per row then eliminated.
            for r in range(nr):
                th = w_hi[r] * r_hi[r] - rc_hi[r] / t_hi[r] if hi_on[r] else 0.0
                tl = w_lo[r] * r_lo[r] - rc_lo[r] / t_lo[r] if lo_on[r] else 0.0
                rho[r] = th - tl
            for a in range(na):
                th = wa_hi[a] * ra_hi[a] - rca_hi[a] / ta_hi[a] if ahi_on[a] else 0.0
                tl = wa_lo[a] * ra_lo[a] - rca_lo[a] / ta_lo[a] if alo_on[a] else 0.0
                b_z[a] = -r_dz[a] - (th - tl)
            for r in range(nr):
                if s_idx[r] >= 0:
                    b_z[s_idx[r]] -= s_coef[r] * rho[r]
                if z_idx[r] >= 0:
                    b_z[z_idx[r]] -= z_coef[r] * rho[r]
            # Eliminate the private auxiliaries (their rows' other entries take the rest).
            for r in range(nr):
                zi = z_idx[r]
                if zi >= 0:
                    f = (w_hi[r] + w_lo[r]) * z_coef[r] / h_aux[zi] * b_z[zi]
                    rho[r] += f
                    if s_idx[r] >= 0:
                        b_z[s_idx[r]] -= f * s_coef[r]
            gx[:] = 0.0
            _scatter_rows(rho, blk, coef, d, gx)
            for a in range(na):  # then the shared ones
                c0 = s_blk[a]
                if c0 >= 0:
                    for k in range(d):
                        gx[c0 + k] += w_shared[a, k] * b_z[a] / h_aux[a]
            b_u[:] = -r_du - t_mat.T @ gx
            _cholesky_solve(lower, b_u, du)
            dx = t_mat @ du
            for a in range(na):
                c0 = s_blk[a]
                if c0 >= 0:
                    acc = b_z[a]
                    for k in range(d):
                        acc -= w_shared[a, k] * dx[c0 + k]
                    dz[a] = acc / h_aux[a]
            # The row changes without the private auxiliaries (dg), then those.
            for r in range(nr):
                acc = 0.0
                for b in range(2):
                    c0 = blk[r, b]
                    if c0 >= 0:
                        for k in range(d):
                            acc += coef[r, b, k] * dx[c0 + k]
                if s_idx[r] >= 0:
                    acc += s_coef[r] * dz[s_idx[r]]
                dg[r] = acc
            for a in range(na):
                r = z_row[a]
                if s_blk[a] < 0:
                    if r >= 0:
                        dz[a] = (b_z[a] - (w_hi[r] + w_lo[r]) * z_coef[r] * dg[r]) / h_aux[a]
                    else:
                        dz[a] = b_z[a] / h_aux[a]
            for r in range(nr):
                if z_idx[r] >= 0:
                    dg[r] += z_coef[r] * dz[z_idx[r]]
            for r in range(nr):
                if hi_on[r]:
                    dl_hi[r] = w_hi[r] * (dg[r] + r_hi[r]) - rc_hi[r] / t_hi[r]
                    dt_hi[r] = -(rc_hi[r] + t_hi[r] * dl_hi[r]) / l_hi[r]
                else:
                    dl_hi[r], dt_hi[r] = 0.0, 0.0
                if lo_on[r]:
                    dl_lo[r] = w_lo[r] * (-dg[r] + r_lo[r]) - rc_lo[r] / t_lo[r]
                    dt_lo[r] = -(rc_lo[r] + t_lo[r] * dl_lo[r]) / l_lo[r]
                else:
                    dl_lo[r], dt_lo[r] = 0.0, 0.0
            for a in range(na):
                if ahi_on[a]:
                    dla_hi[a] = wa_hi[a] * (dz[a] + ra_hi[a]) - rca_hi[a] / ta_hi[a]
                    dta_hi[a] = -(rca_hi[a] + ta_hi[a] * dla_hi[a]) / la_hi[a]
                else:
                    dla_hi[a], dta_hi[a] = 0.0, 0.0
                if alo_on[a]:
                    dla_lo[a] = wa_lo[a] * (-dz[a] + ra_lo[a]) - rca_lo[a] / ta_lo[a]
                    dta_lo[a] = -(rca_lo[a] + ta_lo[a] * dla_lo[a]) / la_lo[a]
                else:
                    dla_lo[a], dta_lo[a] = 0.0, 0.0
            alpha = min(_max_step(t_hi, dt_hi, hi_on), _max_step(t_lo, dt_lo, lo_on),
                        _max_step(l_hi, dl_hi, hi_on), _max_step(l_lo, dl_lo, lo_on),
                        _max_step(ta_hi, dta_hi, ahi_on), _max_step(ta_lo, dta_lo, alo_on),
                        _max_step(la_hi, dla_hi, ahi_on), _max_step(la_lo, dla_lo, alo_on))
        step = min(1.0, _STEP_TO_BOUNDARY * alpha)
        u += step * du
        z += step * dz
        g += step * dg
        for r in range(nr):
            if hi_on[r]:
                t_hi[r] += step * dt_hi[r]
                l_hi[r] += step * dl_hi[r]
            if lo_on[r]:
                t_lo[r] += step * dt_lo[r]
                l_lo[r] += step * dl_lo[r]
        for a in range(na):
            if ahi_on[a]:
                ta_hi[a] += step * dta_hi[a]
                la_hi[a] += step * dla_hi[a]
            if alo_on[a]:
                ta_lo[a] += step * dta_lo[a]
                la_lo[a] += step * dla_lo[a]
        if not np.all(np.isfinite(u)):
            status = FAILED
            break
    for r in range(nr):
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
