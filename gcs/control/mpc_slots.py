"""The DCBF-MPC's D-CBF slots: which K objects (obstacles, other UAVs' published plans) each UAV
gets rows for, and the barrier h with its gradient along a guess, from which the rows are
linearised."""

from __future__ import annotations

import numpy as np

from .barrier import FloatArray, IntArray, PredictedObstacles, obstacle_distance
from .geometry import ball_pairs
from .mpc_model import MpcConfig, PlanProblem, Traffic, reach_m
from .safety import BoolArray


def select_slots(config: MpcConfig, pos: FloatArray, vel: FloatArray, rad: FloatArray, guess: FloatArray,
                 obs_at: PredictedObstacles, trf: Traffic) -> tuple[IntArray, IntArray, BoolArray]:
    """The K objects each UAV gets rows for: (n, K) obstacle index or -1, traffic index or -1,
    and the active mask. Candidates within reach (k-d tree), ranked by their smallest h along
    the guess."""
    cfg, hor, k_slots = config, config.horizon, config.slots
    n, d = pos.shape
    reach = reach_m(cfg, vel, d) + cfg.backoff_m
    cand_i, cand_o, cand_t, cand_h = [], [], [], []
    o0 = obs_at.at[0]
    if o0.count:
        drift = hor * cfg.dt_s * (np.linalg.norm(o0.vel_mps, axis=1) + np.maximum(o0.radius_rate_mps, 0))
        ball = reach + rad + float(np.max(o0.radius_m + o0.margin_m + drift)) + 1e-9
        ii, oo = ball_pairs(pos[:, :2], ball, o0.pos_m[:, :2])
        if ii.size:
            dist, _ = obs_at.distance(guess[ii, : hor + 1], oo)
            hmin = (dist - o0.margin_m[oo, None] - rad[ii, None]).min(axis=1)
            dist0, _ = obstacle_distance(pos[ii], o0, oo)
            keep = dist0 - o0.margin_m[oo] - rad[ii] <= reach[ii] + drift[oo]
            cand_i.append(ii[keep])
            cand_o.append(oo[keep])
            cand_t.append(np.full(int(keep.sum()), -1))
            cand_h.append(hmin[keep])
    m = trf.pos_m.shape[0]
    if m and n:
        path = trf.pos_m[:, : hor + 1]
        spread = float(np.max(np.linalg.norm(path - path[:, :1], axis=2)))
        ball = reach + rad + float(np.max(trf.radius_m)) + cfg.pair_margin_m + spread + 1e-9
        ii, jj = ball_pairs(pos, ball, path[:, 0])
        keep = trf.owner[jj] != ii
        ii, jj = ii[keep], jj[keep]
        if ii.size:
            sep = np.linalg.norm(guess[ii] - path[jj], axis=2) - (rad[ii] + trf.radius_m[jj]
                                                                  + cfg.pair_margin_m)[:, None]
            gap0 = (np.linalg.norm(pos[ii, None] - path[jj], axis=2).min(axis=1) - rad[ii] - trf.radius_m[jj]
                    - cfg.pair_margin_m)
            keep = gap0 <= reach[ii]
            cand_i.append(ii[keep])
            cand_o.append(np.full(int(keep.sum()), -1))
            cand_t.append(jj[keep])
            cand_h.append(sep.min(axis=1)[keep])
    slot_obs = np.full((n, k_slots), -1, dtype=np.int64)
    slot_trf = np.full((n, k_slots), -1, dtype=np.int64)
    if not cand_i:
        return slot_obs, slot_trf, np.zeros((n, k_slots), dtype=bool)
    ci, co, ct, ch = (np.concatenate(x) for x in (cand_i, cand_o, cand_t, cand_h))
    order = np.lexsort((ch, ci))  # by UAV, most threatening first
    ci, co, ct = ci[order], co[order], ct[order]
    first = np.searchsorted(ci, ci)
    rank = np.arange(ci.size) - first
    sel = rank < k_slots
    slot_obs[ci[sel], rank[sel]] = co[sel]
    slot_trf[ci[sel], rank[sel]] = ct[sel]
    return slot_obs, slot_trf, (slot_obs >= 0) | (slot_trf >= 0)

def slot_barriers(config: MpcConfig, prob: PlanProblem, pbar: FloatArray,
                  linearise: bool = False) -> tuple[FloatArray, FloatArray]:
    """h (n, K, H+1) and unit gradients (n, K, H+1, d) of every slot of prob's UAVs along pbar
    (0 where unused); `linearise`: the (h, g) to build rows from (see _face_the_uav), not the true h."""
    hor = config.horizon
    rad, slot_obs, slot_trf, obs_at, trf = prob.rad, prob.slot_obs, prob.slot_trf, prob.obs_at, prob.traffic
    n, k_slots = slot_obs.shape
    d = pbar.shape[2]
    h = np.zeros((n, k_slots, hor + 1))
    g = np.zeros((n, k_slots, hor + 1, d))
    ui, si = np.nonzero(slot_obs >= 0)
    if ui.size:
        oo = slot_obs[ui, si]
        dist, grad = obs_at.distance(pbar[ui, : hor + 1], oo)
        h[ui, si] = dist - obs_at.at[0].margin_m[oo, None] - rad[ui, None]
        g[ui, si] = grad
    ui, si = np.nonzero(slot_trf >= 0)
    if ui.size:
        jj = slot_trf[ui, si]
        diff = pbar[ui] - trf.pos_m[jj, : hor + 1]
        norm = np.linalg.norm(diff, axis=2)
        unit = np.zeros_like(diff)
        ok = norm > 1e-12
        unit[ok] = diff[ok] / norm[ok][:, None]
        unit[~ok, 0] = 1.0  # coincident: any unit vector is a subgradient of the norm
        h[ui, si] = norm - (rad[ui] + trf.radius_m[jj] + config.pair_margin_m)[:, None]
        g[ui, si] = unit
    if linearise:
        _face_the_uav(config, prob, pbar, h, g)
    return h, g

def _face_the_uav(config: MpcConfig, prob: PlanProblem, pbar: FloatArray, h: FloatArray, g: FloatArray) -> None:
    """Where the guess runs INTO an object (h < 0 at k >= 1), its gradient there can point the
    wrong way (past the centre it points on through). Use instead the supporting half-plane
    that faces the UAV's current position: g = unit(p_0 - c_k) horizontally and the row
    g^T (p - c_k) >= R, which still lies outside the disc / cylinder / other UAV (any unit g
    gives an inner approximation). Measured: a normal perpendicular to the relative motion
    ("pass beside", one side per object) crashed 7 of 100 benchmark rounds where this did 4."""
    hor = config.horizon
    rad, slot_obs, slot_trf, obs_at, trf = prob.rad, prob.slot_obs, prob.slot_trf, prob.obs_at, prob.traffic
    bad = h[:, :, 1:] < 0.0
    if not bad.any():
        return
    ui, si, kk = np.nonzero(bad)
    kk = kk + 1
    centre = np.zeros((ui.size, pbar.shape[2]))
    size = np.zeros(ui.size)
    is_obs = slot_obs[ui, si] >= 0
    for k in np.unique(kk[is_obs]):
        sel = np.flatnonzero(is_obs & (kk == k))
        oo = slot_obs[ui[sel], si[sel]]
        o_k = obs_at.at[k]
        centre[sel] = o_k.pos_m[oo]
        size[sel] = o_k.radius_m[oo] + o_k.margin_m[oo] + rad[ui[sel]]
    sel = np.flatnonzero(~is_obs)
    if sel.size:
        jj = slot_trf[ui[sel], si[sel]]
        centre[sel] = trf.pos_m[jj, np.minimum(kk[sel], hor)]
        size[sel] = trf.radius_m[jj] + rad[ui[sel]] + config.pair_margin_m
    face = pbar[ui, 0] - centre
    face[:, 2:] = 0.0  # horizontal: a vertical half-space also bounds a capped cylinder
    norm = np.linalg.norm(face, axis=1)
    ok = norm > 1e-9
    unit = np.zeros_like(face)
    unit[ok] = face[ok] / norm[ok, None]
    unit[~ok, 0] = 1.0
    g[ui, si, kk] = unit
    h[ui, si, kk] = np.einsum("nd,nd->n", unit, pbar[ui, kk] - centre) - size
