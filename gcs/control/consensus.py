"""Consensus formation law (eq 15) on the linearised chains, with the constraints of eq 18.

Horizontal axes (x: U3', y: U2', eq 9-10) are 4th-order chains; for UAV i

  u_i = - m1 (v_i - v*_i) - m2 a_i - m3 j_i                                  (velocity tracking)
        - sum_j a_ij [g0 (p_i - p_j - R_ij) + g1 (v_i - v_j) + g2 (a_i - a_j) + g3 (j_i - j_j)]
        - b [g0 (p_i - p_L - r_i) + g1 (v_i - v_L) + g2 a_i + g3 j_i]         (virtual leader)

which is eq 15 with two additions, both needed for stability and stated here so nobody
relies on the paper's version: (1) the common mode of eq 15 (the Laplacian's zero eigenvalue)
obeys x'''' = -m x', whose characteristic polynomial s(s^3 + m) has roots with positive real
part, so the velocity-tracking term also damps acceleration and jerk (m2, m3); (2) the
virtual leader is a graph node pinned to every UAV with weight b, so the formation follows
the reference trajectory instead of drifting with its initial centroid. The vertical axis
(U1', eq 11) is the 2nd-order law of eq 15 with the same kind of absolute damping (qd).
v*_i is the desired velocity: the leader's, or the PSO optimum per UAV (eq 14).

Constraints (eq 18) are enforced by projecting the chain state after every integration
substep, so every setpoint this module returns satisfies them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .errors import ControlError
from .formation import Formation
from .geometry import clip_norm
from .graph import Graph
from .linear_model import GRAVITY_MPS2


@dataclass(frozen=True)
class ConsensusGains:
    gamma_xy: tuple[float, float, float, float]
    velocity: tuple[float, float, float]  # m1 (v - v*), m2 a, m3 j
    gamma_z: tuple[float, float] = (1.0, 2.0)
    altitude: tuple[float, float] = (1.0, 2.0)  # q (z - z*), qd z'
    leader: float = 1.0  # b

    @classmethod
    def pole_placed(cls, omega_radps: float, velocity_share: float = 0.5, leader: float = 1.0,
                    omega_z_radps: float = 1.0, slowest_eigenvalue: float | None = None) -> ConsensusGains:
        """Gains putting the slowest mode at a quadruple pole -omega.

        The slowest mode is the smallest eigenvalue mu of L + b I (= b for a complete graph
        with every UAV pinned; pass it for other graphs). (s + w)^4 = s^4 + 4w s^3 + 6w^2 s^2
        + 4w^3 s + w^4; `velocity_share` of each coefficient comes from the absolute
        velocity-tracking terms, the rest from the graph terms.
        """
        mu = slowest_eigenvalue if slowest_eigenvalue is not None else (leader if leader > 0 else 1.0)
        if omega_radps <= 0 or mu <= 0 or not 0 <= velocity_share < 1:
            raise ControlError("omega and the slowest eigenvalue must be positive, 0 <= velocity_share < 1")
        w = omega_radps
        coeff = np.array([w**4, 4 * w**3, 6 * w**2, 4 * w])  # for p, v, a, j
        share = np.array([0.0, velocity_share, velocity_share, velocity_share])
        graph_part = coeff * (1 - share) / mu
        vel_part = coeff * share
        wz = omega_z_radps
        return cls(
            gamma_xy=tuple(float(x) for x in graph_part),
            velocity=(float(vel_part[1]), float(vel_part[2]), float(vel_part[3])),
            gamma_z=(wz * wz * 0.5, wz),
            altitude=(wz * wz * 0.5, wz),
            leader=leader,
        )


@dataclass(frozen=True)
class Limits:
    """Eq 18 bounds. along_track_min_mps: minimum speed along the leader's heading (the paper's
    5 m/s lower speed bound), None for none."""

    speed_max_mps: float = 10.0
    along_track_min_mps: float | None = 5.0
    acc_max_mps2: float = 5.0
    jerk_max_mps3: float = 8.0
    tilt_max_rad: float = math.radians(45.0)
    climb_max_mps: float = 3.0
    descent_max_mps: float = 1.5
    vertical_acc_max_mps2: float = 3.0

    @property
    def horizontal_acc_max_mps2(self) -> float:
        return min(self.acc_max_mps2, GRAVITY_MPS2 * math.tan(self.tilt_max_rad))


@dataclass
class ReferenceState:
    """The GCS's copy of each UAV's linearised chain (NED)."""

    pos_m: np.ndarray
    vel_mps: np.ndarray
    acc_mps2: np.ndarray = field(default=None)  # type: ignore[assignment]
    jerk_mps3: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        self.pos_m = np.array(self.pos_m, dtype=float)
        self.vel_mps = np.array(self.vel_mps, dtype=float)
        if self.pos_m.ndim != 2 or self.pos_m.shape[1] != 3 or self.vel_mps.shape != self.pos_m.shape:
            raise ControlError("pos_m and vel_mps must both be (n, 3)")
        n = self.pos_m.shape[0]
        self.acc_mps2 = np.zeros((n, 3)) if self.acc_mps2 is None else np.array(self.acc_mps2, dtype=float)
        self.jerk_mps3 = np.zeros((n, 3)) if self.jerk_mps3 is None else np.array(self.jerk_mps3, dtype=float)

    def copy(self) -> ReferenceState:
        return ReferenceState(self.pos_m.copy(), self.vel_mps.copy(), self.acc_mps2.copy(), self.jerk_mps3.copy())


@dataclass(frozen=True)
class Leader:
    """The virtual leader / reference trajectory sample: position, velocity, heading, altitude."""

    pos_m: np.ndarray
    vel_mps: np.ndarray
    heading_rad: float


def project_velocity(v: np.ndarray, limits: Limits, heading_rad: float) -> np.ndarray:
    """Euclidean projection of horizontal velocities (..., 2) onto {|v| <= max, v.e >= min}."""
    vmax = limits.speed_max_mps
    out = np.array(v, dtype=float)
    norm = np.linalg.norm(out, axis=-1, keepdims=True)
    on_disc = out * np.minimum(1.0, vmax / np.maximum(norm, 1e-12))
    if limits.along_track_min_mps is None:
        return on_disc
    vmin = min(limits.along_track_min_mps, vmax)
    e = np.array([math.cos(heading_rad), math.sin(heading_rad)])
    c = np.array([-e[1], e[0]])
    along = out @ e
    inside = (along >= vmin)[..., None] & (norm <= vmax)
    # Candidate 1: onto the disc; fine if it keeps the along-track minimum.
    ok_disc = (on_disc @ e >= vmin - 1e-12)[..., None]
    # Candidate 2: onto the line v.e = vmin, clamped to the chord inside the disc (the chord's
    # ends are the nearest feasible points when both single projections fail).
    half_chord = math.sqrt(max(vmax * vmax - vmin * vmin, 0.0))
    cross = np.clip(out @ c, -half_chord, half_chord)
    on_line = vmin * e + cross[..., None] * c
    return np.where(inside, out, np.where(ok_disc, on_disc, on_line))


def _drop_outward(x: np.ndarray, unit: np.ndarray, rows: np.ndarray) -> None:
    """In place: remove from x[rows, :2] its positive component along the unit vectors `unit`."""
    outward = np.sum(x[rows, :2] * unit, axis=1)
    x[rows, :2] -= np.maximum(outward, 0.0)[:, None] * unit


class ConsensusFormation:
    """Eq 15 over a graph for a formation, integrating the constrained chains."""

    def __init__(self, graph: Graph, formation: Formation, gains: ConsensusGains, limits: Limits | None = None,
                 check_stability: bool = True, join_band_m: float = 1.0):
        if graph.n != formation.n:
            raise ControlError(f"graph has {graph.n} nodes but the formation {formation.n} slots")
        self.graph = graph
        self.formation = formation
        self.gains = gains
        self.limits = limits or Limits()
        if join_band_m <= 0:
            raise ControlError(f"join_band_m must be > 0, got {join_band_m}")
        self.join_band_m = join_band_m
        # Sparse: a k-nearest graph of a big cluster keeps the law O(n).
        self.laplacian = sp.csr_matrix(graph.laplacian)
        if check_stability:
            from .stability import check_gains

            check_gains(gains, graph)

    @property
    def n(self) -> int:
        return self.graph.n

    def velocity_response(self) -> tuple[float, float, float]:
        """(kv, ka, kj): how a chain's snap answers its own velocity error, acceleration and jerk
        (u = -kv (v - v*) - ka a - kj j when the graph agrees), for predictors such as the PSO's."""
        g, m, b = self.gains.gamma_xy, self.gains.velocity, self.gains.leader
        return m[0] + b * g[1], m[1] + b * g[2], m[2] + b * g[3]

    def slots(self, leader: Leader) -> np.ndarray:
        return leader.pos_m + self.formation.offsets_ned(leader.heading_rad)

    def inputs(self, s: ReferenceState, leader: Leader, v_star: np.ndarray | None = None) -> np.ndarray:
        """(n, 3): horizontal snap (U3', U2') and vertical acceleration (U1')."""
        g0, g1, g2, g3 = self.gains.gamma_xy
        m1, m2, m3 = self.gains.velocity
        b = self.gains.leader
        lap = self.laplacian
        off = self.formation.offsets_ned(leader.heading_rad)
        p, v, a, j = s.pos_m[:, :2], s.vel_mps[:, :2], s.acc_mps2[:, :2], s.jerk_mps3[:, :2]
        slot_err = p - leader.pos_m[:2] - off[:, :2]
        if v_star is None:
            vs = np.broadcast_to(leader.vel_mps[:2], (self.n, 2))
            consensus = lap @ (g0 * (p - off[:, :2]) + g1 * v + g2 * a + g3 * j)
        else:
            # With an optimiser's velocity v* (PSO, eq 14) the join is the optimiser's: v* already
            # closes the position loop with the limits and the braking distance in view, so the
            # position terms act only inside `join_band_m` (saturated beyond it; eq 15 exactly
            # inside, where the optimum tends to the leader's velocity), and the graph agrees on
            # velocity *tracking errors* v - v* (UAVs joining from different sides need
            # different velocities until they are in formation).
            vs = np.asarray(v_star, dtype=float)[:, :2]
            band = self.join_band_m
            sat_err = slot_err * np.minimum(1.0, band / np.maximum(np.linalg.norm(slot_err, axis=1, keepdims=True),
                                                                    1e-12))
            consensus = lap @ (g0 * sat_err + g1 * (v - vs) + g2 * a + g3 * j)
            slot_err = sat_err
        pinned = b * (g0 * slot_err + g1 * (v - vs) + g2 * a + g3 * j)
        u_xy = -m1 * (v - vs) - m2 * a - m3 * j - consensus - pinned
        gz0, gz1 = self.gains.gamma_z
        q, qd = self.gains.altitude
        z, vz = s.pos_m[:, 2], s.vel_mps[:, 2]
        z_star = leader.pos_m[2] + off[:, 2]
        u_z = -q * (z - z_star) - qd * (vz - leader.vel_mps[2]) - lap @ (gz0 * (z - off[:, 2]) + gz1 * vz)
        return np.column_stack([u_xy, u_z])

    def project(self, s: ReferenceState, heading_rad: float) -> None:
        """Enforce eq 18 on the chain state in place."""
        lim = self.limits
        s.jerk_mps3[:, :2] = clip_norm(s.jerk_mps3[:, :2], lim.jerk_max_mps3)
        s.jerk_mps3[:, 2] = 0.0
        a_max = lim.horizontal_acc_max_mps2
        acc_norm = np.linalg.norm(s.acc_mps2[:, :2], axis=1)
        at_limit = acc_norm >= a_max * (1 - 1e-9)
        if at_limit.any():
            # Anti-windup: a jerk pushing the acceleration further out of its disc only winds up
            # the jerk state (it would have to unwind before the acceleration can turn, which is
            # an overshoot); keep only its tangential and inward parts.
            _drop_outward(s.jerk_mps3, s.acc_mps2[at_limit, :2] / acc_norm[at_limit, None], at_limit)
        s.acc_mps2[:, :2] = clip_norm(s.acc_mps2[:, :2], a_max)
        s.acc_mps2[:, 2] = np.clip(s.acc_mps2[:, 2], -lim.vertical_acc_max_mps2, lim.vertical_acc_max_mps2)
        v = s.vel_mps
        projected = project_velocity(v[:, :2], lim, heading_rad)
        moved = np.any(np.abs(projected - v[:, :2]) > 1e-12, axis=1)
        if moved.any():
            # Drop the acceleration component pushing out of the set again (along the correction).
            push = v[moved, :2] - projected[moved]
            unit = push / np.maximum(np.linalg.norm(push, axis=1, keepdims=True), 1e-12)
            _drop_outward(s.acc_mps2, unit, moved)
            _drop_outward(s.jerk_mps3, unit, moved)
        v[:, :2] = projected
        v[:, 2] = np.clip(v[:, 2], -lim.climb_max_mps, lim.descent_max_mps)

    def advance(self, s: ReferenceState, leader_at, t_s: float, dt_s: float, substeps: int = 10,
                v_star: np.ndarray | None = None) -> ReferenceState:
        """Integrate the chains from t_s over dt_s; `leader_at(t)` gives the reference. Returns a new state."""
        if dt_s <= 0 or substeps < 1:
            raise ControlError("dt_s must be > 0 and substeps >= 1")
        out = s.copy()
        h = dt_s / substeps
        for k in range(substeps):
            leader = leader_at(t_s + k * h)
            u = self.inputs(out, leader, v_star)
            # Semi-implicit (symplectic) Euler on the chain: stable for the stiff jerk states.
            out.jerk_mps3[:, :2] += h * u[:, :2]
            out.acc_mps2[:, 2] = u[:, 2]
            out.acc_mps2[:, :2] += h * out.jerk_mps3[:, :2]
            self.project(out, leader.heading_rad)
            out.vel_mps += h * out.acc_mps2
            self.project(out, leader.heading_rad)
            out.pos_m += h * out.vel_mps
        return out
