"""Event-triggered DCBF-MPC (paper eq 35-38) with the CLF conflict-resolution factor Theta.

Per UAV: double integrator x = [p, v], u = a, horizon H steps of dt, positions relative to the
UAV's own start (metres of motion, so OSQP's tolerances mean the same far from the origin).

    min  sum_k w_p ||p_k - r_k||^2 (w_T at k = H) + w_v ||v_k - r'_k||^2 + w_u ||u_k||^2
         + w_du ||u_k - u_{k-1}||^2 + w_ut ||u_0 - u~||^2 + c_Theta Theta_k^2
         + c_omega sum (omega_kj - 1)^2 + rho_1 s_k + rho_2 s_k^2
    s.t. dynamics; |u_k| <= a_max and |v_k| <= v_max as norms (inscribed polygons, see below);
         D-CBF  h_j(x_{k+1}) + s_k >= omega_kj (1 - gamma) h_ref,kj,  0 <= omega_kj <= 1   (eq 33/35)
         CLF    V(x_{k+1}) <= (1 - alpha) V(x_k) + Theta_k,  Theta_k >= 0,  s_k >= 0

Why this shape (measured on bench avoidance, see bench/avoidance_methods.py):
  * The drive to the goal is a tracking cost to a reference r_k in metres: a carrot that leaves
    the UAV's position towards the goal at cruise speed (or a caller-given path). The paper's CLF
    V = ||p - p_goal||^2 is kept as the relaxed constraint with its Theta, but normalised by its
    value at the start, V0: in m^2 it reached ~2,500 far from the goal and dominated the cost
    (OSQP needed thousands of iterations and traded slack against it).
  * FIXED sparsity: every UAV has exactly K D-CBF slots per step (the K objects - obstacles or
    other UAVs' published plans - with the smallest h along the initial guess); unused slots keep
    their entries with value 0 and lower bound -inf. Every UAV's problem then has the same
    pattern, so one solver per batch size is set up once and afterwards only update()d and
    warm-started; a batch is padded to a size bucket (1, 2, 3, 4, 6, 8, 12, ...).
  * Norm limits: |u| <= a_max and |v| <= v_max are inscribed regular polygons (8 sides by default,
    its vertices on the circle), rotated so a vertex points along the UAV's way to the goal: the
    plan never exceeds the norm limit (the same limit every benchmark method gets) and still
    reaches full speed on its way. In 3-D the vertical axis keeps a box.
  * One shared slack s_k per UAV and step keeps every QP feasible; its weights make it an exact
    penalty (s = 0 whenever the rows can be met), so plans only enter the margin when nothing
    else is possible, and the result reports how far (min_h_m).
  * per_uav_solves: the same QPs solved one UAV at a time on ONE persistent solver (update + warm
    start + solve; every UAV's pattern is identical): each stops after its own iterations instead of
    running as long as the hardest UAV of a block (benchmark: 1.3 vs 2.4 ms of OSQP per UAV plan).
The signed distance to a disc / capped cylinder / other UAV is convex, so the linearised rows are
inner approximations: the TRUE h of the returned plan is at least the linear one. Where the guess
runs INTO an object, the row is the half-plane facing the UAV instead (_face_the_uav). A second
SQP iteration (re-linearised at the first plan) runs only for UAVs whose plan moved more than
sqp_tol_m from the guess or needed slack; a plan still needing slack is re-tried from three other
guesses (brake, swerve left, swerve right) and the least-slack plan is kept.

h_ref,kj = max(h_j(xbar_k), min(0, h_j(x_0)) (1 - gamma)^k): with a safe current state h_ref >= 0,
so an accepted plan without slack has h >= 0 at every step; from an unsafe state it must recover
at least geometrically.

Modules, by job: mpc_model (configuration, inputs, results, the double integrator), mpc_layout
(the QP's variables, rows and fixed pattern), mpc_slots (D-CBF slot selection and linearisation),
mpc_solver (the QP solves), mpc_planner (DcbfMpc: SQP, re-tries, fallback), mpc_trigger (eq 37-38)
and mpc_cluster (EventTriggeredMpc). This module is the public entry.
"""

from .mpc_cluster import ControlStep, EventTriggeredMpc, StallDetour
from .mpc_model import MpcConfig, MpcResult, Traffic, brake_plan, rollout
from .mpc_planner import DcbfMpc
from .mpc_trigger import TRIGGER_REASONS, EventTrigger, trigger_batch

__all__ = ["TRIGGER_REASONS", "ControlStep", "DcbfMpc", "EventTrigger", "EventTriggeredMpc", "MpcConfig", "MpcResult",
           "StallDetour", "Traffic", "brake_plan", "rollout", "trigger_batch"]
