"""Discrete-time control barrier functions (paper eq 31-34) and their one-step linearisation.

Geometry (common local frame, metres, d = 2 or 3):
  - UAVs are points with a radius (``d_safe^{uav}`` of eq 34: the rotor-tip clearance).
  - Obstacles are discs in 2-D and vertical cylinders in 3-D (distance measured horizontally;
    an optional vertical extent [z_min, z_max] along the third axis caps them: with NED that is
    z_min = -height_top, z_max = -height_bottom). They may move (velocity, the phi term of eq 31)
    and grow (radius rate, the varphi term of eq 31).

Barrier (eq 34): h = sd(p, obstacle) - d_safe_obs - r_uav, where sd is the signed distance from
the UAV centre to the obstacle surface (||p - x_obs|| - l_obs for a disc). A UAV-UAV pair uses
the other UAV as a sphere: h_ij = ||p_i - p_j|| - r_i - r_j - pair_margin.

D-CBF (eq 33): h(x_{k+1}) >= w_h (1 - gamma) h(x_k).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .errors import ControlError

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

# Stand-in for "no vertical cap": keeps the capped-cylinder formulas free of inf - inf.
_FAR_M = 1e9
# Below this a relative position counts as coincident and gets the deterministic normal.
_EPS_M = 1e-12


def _vec(a: object, n: int, name: str, default: float | None = None) -> FloatArray:
    if a is None:
        if default is None:
            raise ControlError(f"{name} is required")
        return np.full(n, default, dtype=float)
    arr = np.asarray(a, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ControlError(f"{name} must have shape ({n},), got {arr.shape}")
    if np.any(np.isnan(arr)):
        raise ControlError(f"{name} contains NaN")
    return arr


@dataclass(frozen=True)
class Obstacles:
    """M obstacles: discs (d=2) or vertical cylinders (d=3), possibly moving and growing."""

    pos_m: FloatArray  # (M, d) centre (axis point for cylinders)
    radius_m: FloatArray  # (M,) l_obs of eq 34
    vel_mps: FloatArray | None = None  # (M, d), default at rest
    radius_rate_mps: FloatArray | None = None  # (M,) growth rate, default 0
    margin_m: FloatArray | float = 0.0  # (M,) d_safe_obs of eq 34
    z_min_m: FloatArray | None = None  # (M,) d=3 only: lower end of the cylinder on axis 2
    z_max_m: FloatArray | None = None  # (M,) d=3 only: upper end

    def __post_init__(self) -> None:
        pos = np.asarray(self.pos_m, dtype=float)
        if pos.ndim != 2 or pos.shape[1] not in (2, 3):
            raise ControlError(f"obstacle pos_m must be (M, 2) or (M, 3), got {pos.shape}")
        m, d = pos.shape
        if not np.all(np.isfinite(pos)):
            raise ControlError("obstacle pos_m must be finite")
        radius = _vec(self.radius_m, m, "radius_m")
        rate = _vec(self.radius_rate_mps, m, "radius_rate_mps", 0.0)
        margin = _vec(self.margin_m, m, "margin_m", 0.0)
        if np.any(radius < 0) or np.any(margin < 0) or not np.all(np.isfinite(radius)):
            raise ControlError("obstacle radius_m and margin_m must be finite and >= 0")
        vel = np.zeros_like(pos) if self.vel_mps is None else np.asarray(self.vel_mps, dtype=float)
        if vel.shape != pos.shape or not np.all(np.isfinite(vel)) or not np.all(np.isfinite(rate)):
            raise ControlError(f"obstacle vel_mps must be finite with shape {pos.shape}")
        if d == 2 and (self.z_min_m is not None or self.z_max_m is not None):
            raise ControlError("z_min_m/z_max_m only apply to 3-D cylinders")
        zlo = _vec(self.z_min_m, m, "z_min_m", -np.inf)
        zhi = _vec(self.z_max_m, m, "z_max_m", np.inf)
        if np.any(zlo > zhi):
            raise ControlError("z_min_m must not exceed z_max_m")
        for name, val in (("pos_m", pos), ("radius_m", radius), ("vel_mps", vel), ("radius_rate_mps", rate),
                          ("margin_m", margin), ("z_min_m", zlo), ("z_max_m", zhi)):
            object.__setattr__(self, name, val)

    @property
    def dim(self) -> int:
        return int(self.pos_m.shape[1])

    @property
    def count(self) -> int:
        return int(self.pos_m.shape[0])

    @classmethod
    def empty(cls, dim: int) -> Obstacles:
        return cls(pos_m=np.zeros((0, dim)), radius_m=np.zeros(0))

    @classmethod
    def merge(cls, parts: list[Obstacles]) -> Obstacles:
        """One set holding every obstacle of parts, each with all of its own fields (margin,
        velocity, growth rate, vertical extent): nothing of one part is lost to another's defaults."""
        if not parts:
            raise ControlError("merge needs at least one set of obstacles")
        dims = {o.dim for o in parts}
        if len(dims) != 1:
            raise ControlError(f"cannot merge obstacles of dimensions {sorted(dims)}")
        if len(parts) == 1:
            return parts[0]
        three_d = dims == {3}
        return cls(pos_m=np.vstack([o.pos_m for o in parts]),
                   radius_m=np.concatenate([o.radius_m for o in parts]),
                   vel_mps=np.vstack([o.vel_mps for o in parts]),
                   radius_rate_mps=np.concatenate([o.radius_rate_mps for o in parts]),
                   margin_m=np.concatenate([np.asarray(o.margin_m) for o in parts]),
                   z_min_m=np.concatenate([o.z_min_m for o in parts]) if three_d else None,
                   z_max_m=np.concatenate([o.z_max_m for o in parts]) if three_d else None)

    def predicted(self, dt_s: float) -> Obstacles:
        """The obstacles dt_s later under constant velocity and growth rate (radius kept >= 0)."""
        shift = self.vel_mps * dt_s
        zlo, zhi = self.z_min_m, self.z_max_m
        if self.dim == 3:
            zlo, zhi = zlo + shift[:, 2], zhi + shift[:, 2]
        return Obstacles(
            pos_m=self.pos_m + shift,
            radius_m=np.maximum(self.radius_m + self.radius_rate_mps * dt_s, 0.0),
            vel_mps=self.vel_mps,
            radius_rate_mps=self.radius_rate_mps,
            margin_m=self.margin_m,
            z_min_m=zlo if self.dim == 3 else None,
            z_max_m=zhi if self.dim == 3 else None,
        )


def _unit_or_default(vec: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Row norms and unit rows; a (near) zero row gets the first axis, which is a valid
    subgradient of the norm at 0, so any bound built from it stays conservative."""
    norm = np.linalg.norm(vec, axis=1)
    unit = np.zeros_like(vec)
    ok = norm > _EPS_M
    unit[ok] = vec[ok] / norm[ok, None]
    unit[~ok, 0] = 1.0
    return norm, unit


def obstacle_distance(points_m: FloatArray, obstacles: Obstacles, obs_idx: IntArray) -> tuple[FloatArray, FloatArray]:
    """Signed distance from each point to the surface of obstacle obs_idx[r], and a unit (sub)gradient.

    The signed distance to a convex set is convex in the point (inside and outside), so
    sd(p) >= sd(p0) + g^T (p - p0) for the returned g at p0: linear rows built from it are
    inner approximations of the true safe set.
    """
    pts = np.asarray(points_m, dtype=float)
    idx = np.asarray(obs_idx, dtype=np.int64)
    centre = obstacles.pos_m[idx]
    if pts.shape[1] == 2:
        norm, unit = _unit_or_default(pts - centre)
        return norm - obstacles.radius_m[idx], unit
    # 3-D: capped vertical cylinder = infinite cylinder intersected with a slab.
    r_h, unit_h = _unit_or_default(pts[:, :2] - centre[:, :2])
    e_r = r_h - obstacles.radius_m[idx]
    z = pts[:, 2]
    below = obstacles.z_min_m[idx] - z
    above = z - obstacles.z_max_m[idx]
    e_z = np.maximum(np.maximum(below, above), -_FAR_M)
    z_dir = np.where(above >= below, 1.0, -1.0)
    both_out = (e_r > 0) & (e_z > 0)
    rim = np.sqrt(np.where(both_out, e_r, 0.0) ** 2 + np.where(both_out, e_z, 0.0) ** 2)
    dist = np.where(both_out, rim, np.maximum(e_r, e_z))
    grad = np.zeros_like(pts)
    radial = (~both_out) & (e_r >= e_z)
    vertical = (~both_out) & ~radial
    grad[radial, :2] = unit_h[radial]
    grad[vertical, 2] = z_dir[vertical]
    safe_rim = np.where(both_out, rim, 1.0)
    grad[both_out, :2] = unit_h[both_out] * (e_r[both_out] / safe_rim[both_out])[:, None]
    grad[both_out, 2] = z_dir[both_out] * e_z[both_out] / safe_rim[both_out]
    return dist, grad


@dataclass(frozen=True)
class PredictedObstacles:
    """The obstacles predicted at t + k dt, k = 0..steps-1, and all of them merged into one set
    (step k's obstacle j at k * count + j), so a distance along a whole horizon is one call."""

    at: list[Obstacles]
    merged: Obstacles
    count: int

    @classmethod
    def of(cls, obstacles: Obstacles, dt_s: float, steps: int) -> PredictedObstacles:
        at = [obstacles.predicted(k * dt_s) for k in range(steps)]
        return cls(at, Obstacles.merge(at), obstacles.count)

    def distance(self, points_m: FloatArray, obs_idx: IntArray) -> tuple[FloatArray, FloatArray]:
        """Signed distance (r, S) and unit (sub)gradient (r, S, d) from point k of each row of
        points_m (r, S, d) to obstacle obs_idx[row] as predicted at step k (S <= steps)."""
        r, steps, d = points_m.shape
        flat = (np.asarray(obs_idx, dtype=np.int64)[:, None] + self.count * np.arange(steps)[None]).ravel()
        dist, grad = obstacle_distance(points_m.reshape(-1, d), self.merged, flat)
        return dist.reshape(r, steps), grad.reshape(r, steps, d)


def pair_h(pos_m: FloatArray, radius_m: FloatArray, i_idx: IntArray, j_idx: IntArray,
           margin_m: float = 0.0) -> FloatArray:
    """Eq 34 for UAV pairs: ||p_i - p_j|| - r_i - r_j - margin."""
    pos = np.asarray(pos_m, dtype=float)
    rad = np.asarray(radius_m, dtype=float)
    i, j = np.asarray(i_idx, dtype=np.int64), np.asarray(j_idx, dtype=np.int64)
    return np.linalg.norm(pos[i] - pos[j], axis=1) - rad[i] - rad[j] - margin_m


def obstacle_h(pos_m: FloatArray, radius_m: FloatArray, obstacles: Obstacles, agent_idx: IntArray,
               obs_idx: IntArray) -> FloatArray:
    """Eq 34 for UAV-obstacle pairs: sd(p_i, obstacle) - d_safe_obs - r_i."""
    pos = np.asarray(pos_m, dtype=float)
    a, o = np.asarray(agent_idx, dtype=np.int64), np.asarray(obs_idx, dtype=np.int64)
    dist, _ = obstacle_distance(pos[a], obstacles, o)
    return dist - obstacles.margin_m[o] - np.asarray(radius_m, dtype=float)[a]


def predict_double_integrator(pos_m: FloatArray, vel_mps: FloatArray, acc_mps2: FloatArray,
                              dt_s: float) -> tuple[FloatArray, FloatArray]:
    """Exact one-step double integrator: p + v dt + dt^2 a / 2, v + a dt."""
    return pos_m + vel_mps * dt_s + 0.5 * dt_s**2 * acc_mps2, vel_mps + acc_mps2 * dt_s


@dataclass(frozen=True)
class CbfRows:
    """Linearised D-CBF rows in acceleration units:  normal^T (u_i - u_j) >= bound_mps2.

    Obstacle rows have no u_j term. Dividing by dt^2/2 keeps the rows in the same
    units as the commands, which conditions the QP far better than metres would.
    """

    agent_i: IntArray
    agent_j: IntArray  # other UAV, -1 for obstacle rows
    obs_idx: IntArray  # obstacle, -1 for UAV-UAV rows
    normal: FloatArray  # (R, d) unit
    bound_mps2: FloatArray  # (R,)
    h_now_m: FloatArray  # (R,) h(x_k)
    h_pred_m: FloatArray  # (R,) h at k+1 for u = 0 (true, nonlinear)

    @property
    def count(self) -> int:
        return int(self.agent_i.shape[0])

    @classmethod
    def concat(cls, a: CbfRows, b: CbfRows) -> CbfRows:
        return cls(*(np.concatenate([getattr(a, f), getattr(b, f)]) for f in
                     ("agent_i", "agent_j", "obs_idx", "normal", "bound_mps2", "h_now_m", "h_pred_m")))

    def residual_mps2(self, u_mps2: FloatArray) -> FloatArray:
        """normal^T (u_i - u_j) - bound for a command; >= 0 means the row holds without slack."""
        u = np.asarray(u_mps2, dtype=float)
        du = u[self.agent_i].copy()
        has_j = self.agent_j >= 0
        du[has_j] -= u[self.agent_j[has_j]]
        return np.einsum("rd,rd->r", self.normal, du) - self.bound_mps2


def _check_gains(dt_s: float, gamma: float, w_h: float) -> None:
    if not (dt_s > 0 and np.isfinite(dt_s)):
        raise ControlError(f"dt_s must be > 0, got {dt_s}")
    if not 0.0 < gamma <= 1.0:
        raise ControlError(f"gamma must lie in (0, 1], got {gamma}")
    if not 0.0 <= w_h <= 1.0:
        raise ControlError(f"w_h must lie in [0, 1], got {w_h}")


def uav_pair_rows(pos_m: FloatArray, vel_mps: FloatArray, radius_m: FloatArray, i_idx: IntArray, j_idx: IntArray,
                  dt_s: float, gamma: float, w_h: float, pair_margin_m: float = 0.0,
                  backoff_m: float = 0.0) -> CbfRows:
    """Linearised eq 33 for UAV pairs, coupled in (u_i, u_j).

    With Dp = p_i - p_j predicted at u = 0 (Dp_pred = Dp + Dv dt) and n its unit vector,
        n^T (Dp_pred + dt^2/2 (u_i - u_j)) - R >= w_h (1 - gamma) h_k + backoff.
    Conservative: for any unit n, n^T a <= ||a||, so the left side never exceeds the true
    h(x_{k+1}); a command satisfying the row satisfies the true D-CBF condition. This holds for
    any unit n, which is why coincident points may take the deterministic first-axis normal.
    """
    _check_gains(dt_s, gamma, w_h)
    pos, vel = np.asarray(pos_m, dtype=float), np.asarray(vel_mps, dtype=float)
    rad = np.asarray(radius_m, dtype=float)
    i, j = np.asarray(i_idx, dtype=np.int64), np.asarray(j_idx, dtype=np.int64)
    reach = rad[i] + rad[j] + pair_margin_m
    dp_now = pos[i] - pos[j]
    dp_pred = dp_now + (vel[i] - vel[j]) * dt_s
    _, n = _unit_or_default(dp_pred)
    h_now = np.linalg.norm(dp_now, axis=1) - reach
    h_lin0 = np.einsum("rd,rd->r", n, dp_pred) - reach  # equals the true h_pred except for coincident points
    c = 0.5 * dt_s**2
    bound = (w_h * (1.0 - gamma) * h_now + backoff_m - h_lin0) / c
    return CbfRows(i, j, np.full(i.shape[0], -1, dtype=np.int64), n, bound, h_now,
                   np.linalg.norm(dp_pred, axis=1) - reach)


def obstacle_rows(pos_m: FloatArray, vel_mps: FloatArray, radius_m: FloatArray, obstacles: Obstacles,
                  agent_idx: IntArray, obs_idx: IntArray, dt_s: float, gamma: float, w_h: float,
                  backoff_m: float = 0.0) -> CbfRows:
    """Linearised eq 33 for UAV-obstacle pairs, the obstacle moved and grown over dt (eq 31).

    g is the unit (sub)gradient of the signed distance at the predicted (u = 0) position; by
    convexity of the signed distance, h_pred + g^T (dt^2/2 u) <= true h(x_{k+1}), so the row
    is conservative exactly like the pair rows (for a disc g^T a <= ||a||).
    """
    _check_gains(dt_s, gamma, w_h)
    pos, vel = np.asarray(pos_m, dtype=float), np.asarray(vel_mps, dtype=float)
    a, o = np.asarray(agent_idx, dtype=np.int64), np.asarray(obs_idx, dtype=np.int64)
    h_now = obstacle_h(pos, radius_m, obstacles, a, o)
    nxt = obstacles.predicted(dt_s)
    dist, g = obstacle_distance(pos[a] + vel[a] * dt_s, nxt, o)
    h_pred = dist - nxt.margin_m[o] - np.asarray(radius_m, dtype=float)[a]
    bound = (w_h * (1.0 - gamma) * h_now + backoff_m - h_pred) / (0.5 * dt_s**2)
    return CbfRows(a, np.full(a.shape[0], -1, dtype=np.int64), o, g, bound, h_now, h_pred)


def next_h(pos_m: FloatArray, vel_mps: FloatArray, u_mps2: FloatArray, radius_m: FloatArray, rows: CbfRows,
           dt_s: float, obstacles: Obstacles | None = None, pair_margin_m: float = 0.0) -> FloatArray:
    """TRUE (nonlinear) h(x_{k+1}) of each row after applying u for one step."""
    p1, _ = predict_double_integrator(np.asarray(pos_m, float), np.asarray(vel_mps, float),
                                      np.asarray(u_mps2, float), dt_s)
    out = np.empty(rows.count)
    pair = rows.agent_j >= 0
    out[pair] = pair_h(p1, radius_m, rows.agent_i[pair], rows.agent_j[pair], pair_margin_m)
    if np.any(~pair):
        if obstacles is None:
            raise ControlError("obstacle rows need the obstacles")
        out[~pair] = obstacle_h(p1, radius_m, obstacles.predicted(dt_s), rows.agent_i[~pair], rows.obs_idx[~pair])
    return out
