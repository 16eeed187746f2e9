"""The routing MDP of Section 4.4 over N episodes at once, in numpy: the hot path of SLPR training.

Curve: the cubic NURBS over [start stub, free..., (end stub)] (ports.py) with a start-clamped
uniform knot vector, U_i = clip(i - 3, 0, m) (m = n - 3 once the end is clamped, unbounded while the
route is open), the same curve as ``slpr_planner.nurbs.OpenRoute`` / ``ports.route_curve`` with the
parameter scaled by m. Because the knots only grow at the end, appending a control point never
moves earlier segments, and clamping the end on arrival keeps every open segment as well; the
newest segment j (on [j, j+1]) depends only on control points j..j+3 and on how close j is to the
clamped ends. Its basis at fixed parameter samples is therefore one of a few (K, 4) matrices,
precomputed once; one einsum evaluates the newest segment of every episode in homogeneous
coordinates.

Sampling (Delta l, Eq. 19-20): each segment is evaluated at ``dense_samples`` parameter values, its
arc length is the cumulative chord length, and the potential samples are interpolated at the global
arc lengths k * Delta l (k = 0, 1, ...; half-open per segment so a boundary sample is counted once),
so a finished episode has sampled the whole route every Delta l from P_s, as the evaluation does.

State (Eq. 15, extended), 19 floats (``EnvConfig.cylindrical_frame``: below): [P_a / scale, (P_{t-2} - P_a) / scale, a_t, D / ray_range]
with P_a the last control point, scale = the layout space's outer (nacelle) radius so coordinates
are in [-1, 1], a_t the unit direction in which the route enters the end stub, and D the 10 ray
distances of the potential table. The task is P_{t-2}, the end stub's first point (not P_t as in
Eq. 15), because arrival (Eq. 21) is judged against it. a_t is beyond the paper: for one task it
is a constant, but a policy trained across tasks must know from which side to arrive, or the
closing bend into the end stub is too sharp for the bend rule (an engine policy without it
arrived on 100% of random tasks and bendably on 4%).

With ``EnvConfig.cylindrical_frame`` (beyond the paper, for an engine policy) the state and the
step are in the annulus' own frame: position (rho, theta scale / pi, z), the task as (delta rho,
rho x wrapped delta theta, delta z), a_t in the local (radial, tangential, axial) frame, and the
action's step along those axes. "Towards the goal" then follows the annulus round the engine;
in Cartesian terms it is the chord through the core (a pretrained Cartesian policy cut through
the casing on 1 m pipes, 200 violating samples per route). The start stub's straight span
is fixed: it counts in the arc length from the start but is never sampled (``check_ports`` vets it). Each episode carries its own task, so one policy can be
trained across the tasks of an engine (goal-conditioned by construction).

Arrival (Eq. 21) is at P_{t-2}, or with ``EnvConfig.arrival_lead_mm`` at a lead-in point that far
before it on the stub's axis, which the closing then passes as one more free control point: the
route arrives lined up and the closing bend can meet the bend rule (``_lead_in``). With
``EnvConfig.closable_arrival`` a step into the arrival sphere arrives only if that closing bend
meets the rule (``_closable``).

Action (Eq. 16), 4 floats clipped to [-1, 1]: step = action[:3] * max_step_mm, weight = w_min *
(w_max / w_min) ** ((action[3] + 1) / 2) (log-uniform, so action 0 is the geometric-mean weight).
Beyond the paper (``EnvConfig.bend_margin``): the step is then turned toward the previous
control polygon leg (the port axis for the first step) just enough that the curve's curvature
at their joint stays within the bend-radius rule, so the policy can only draw bendable shapes.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from slpr_planner.ports import STRAIGHT_PER_SPACING, STUB_POINTS, port_control_points
from slpr_planner.rl import rewards
from slpr_planner.rl.config import EnvConfig, RewardWeights

STATE_SIZE = 19
ACTION_SIZE = 4


@dataclass(frozen=True)
class RoutingTask:
    """One routing task as the environment needs it: the port control points (mm).

    start: (STUB_POINTS, 3) start stub from P_s; end: (STUB_POINTS, 3) end stub ending at P_t.
    """

    task_id: str
    diameter: float
    start: np.ndarray
    end: np.ndarray
    min_bend_radius_mm: float = 0.0  # the bend-radius rule (R6); 0: no bend term

    @classmethod
    def from_spec(cls, task, straight_mm: float | None = None,
                  min_bend_radius_mm: float | None = None) -> "RoutingTask":
        """From a scene TaskSpec, with the port stubs of ``slpr_planner.ports`` (default: the
        2 D rule defaults, `EngineEnvironment.manufacturing(task)` gives the scene's)."""
        start, end = port_control_points(task, straight_mm)
        radius = 2.0 * float(task.diameter) if min_bend_radius_mm is None else float(min_bend_radius_mm)
        return cls(task.id, float(task.diameter), np.asarray(start, float), np.asarray(end, float), radius)

    @classmethod
    def for_environment(cls, environment, task) -> "RoutingTask":
        """The task under its scene's manufacturing rules."""
        rules = environment.manufacturing(task)
        return cls.from_spec(task, rules.port_straight_mm, rules.min_bend_radius_mm)


@dataclass(frozen=True)
class StateScales:
    """The normalization of state and action, kept with a trained model so fine-tuning on a
    changed scene sees the same inputs: position_mm divides P_a and the task vector, ray_range_mm
    the ray distances; max_step_mm is the step bound of action[:3]."""

    position_mm: float
    ray_range_mm: float
    max_step_mm: float

    @classmethod
    def for_scene(cls, layout, table, config: EnvConfig) -> "StateScales":
        """position = the outer (nacelle) radius; step = config, or (rho_max - rho_min) / 4."""
        step = (float(config.max_step_mm) if config.max_step_mm is not None
                else (float(layout.rho_max) - float(layout.rho_min)) / 4.0)
        return cls(float(layout.rho_max), float(table.ray_range), step)


@dataclass
class EpisodeEnds:
    """The episodes that ended in one step (arrays over those episodes).

    env: (E,) environment index; returns: (E,) undiscounted return; arrived: (E,) bool (terminated
    at the target; the others were truncated at the step limit); violations: (E,) table violation
    samples of the whole route; length_mm: (E,) route length (closed route if arrived, else the open
    curve); steps: (E,); clean: (E,) arrived with zero violations and no bend sharper than the
    bend-radius rule (on the dense samples); routes: for each arrival with zero violations, (env,
    free points (k, 3), free weights (k,), whether it is clean: the bend rule held too); misses:
    the same for each arrival that broke the table, with its violation samples instead (only
    when the environment records them: starts for the shaping polish).
    """

    env: np.ndarray
    returns: np.ndarray
    arrived: np.ndarray
    violations: np.ndarray
    clean: np.ndarray
    length_mm: np.ndarray
    steps: np.ndarray
    routes: list[tuple[int, np.ndarray, np.ndarray, bool]]
    misses: list[tuple[int, np.ndarray, np.ndarray, int]]


@dataclass
class StepResult:
    """obs: (N, STATE_SIZE) state after the step (the final state for episodes that ended);
    reward: (N,); terms: (N, 6) R1..R6 unweighted; terminated, truncated: (N,) bool; ends."""

    obs: np.ndarray
    reward: np.ndarray
    terms: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    ends: EpisodeEnds


def cylindrical_frame(points: np.ndarray) -> np.ndarray:
    """(N, 3, 3): the rows are the unit radial, tangential and axial directions at points (N, 3)
    (the engine axis is z; on the axis itself the radial direction is x)."""
    rho = np.hypot(points[:, 0], points[:, 1])
    c = np.where(rho > 1e-9, points[:, 0] / np.maximum(rho, 1e-9), 1.0)
    sn = np.where(rho > 1e-9, points[:, 1] / np.maximum(rho, 1e-9), 0.0)
    zero, one = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.column_stack([c, sn, zero]), np.column_stack([-sn, c, zero]),
                     np.column_stack([zero, zero, one])], axis=1)


def knot(index: np.ndarray | int, m: float = np.inf) -> np.ndarray:
    """Knot U_i = clip(i - 3, 0, m) of the start-clamped uniform cubic knot vector."""
    return np.clip(np.asarray(index, dtype=np.float64) - 3.0, 0.0, m)


@lru_cache(maxsize=None)
def segment_basis(start_key: int, end_key: int | None, samples: int) -> np.ndarray:
    """(samples, 4) cubic B-spline basis of one segment at parameters evenly spaced over it.

    start_key: min(j, 3) for segment j (its distance from the clamped start); end_key: min(n - 4 -
    j, 3) for a route with n control points and a clamped end, None while the end is open. Columns
    are the basis functions of control points j..j+3 (Cox-de Boor, Piegl & Tiller A2.2).
    """
    j = start_key
    m = np.inf if end_key is None else float(j + end_key + 1)
    knots = knot(np.arange(j, j + 8), m)  # window U_j .. U_{j+7}, local index = global - j
    u = knots[3] + (knots[4] - knots[3]) * np.linspace(0.0, 1.0, samples)
    span = 3
    basis = np.zeros((samples, 4))
    basis[:, 0] = 1.0
    left = np.zeros((4, samples))
    right = np.zeros((4, samples))
    for degree in range(1, 4):
        left[degree] = u - knots[span + 1 - degree]
        right[degree] = knots[span + degree] - u
        saved = np.zeros(samples)
        for r in range(degree):
            temp = basis[:, r] / (right[r + 1] + left[degree - r])
            basis[:, r] = saved + right[r + 1] * temp
            saved = left[degree - r] * temp
        basis[:, degree] = saved
    return basis


_TURN_FRACTIONS = np.linspace(1.0, 0.0, 6)  # of a step's turn, tried from the whole turn down
_CHECK_SAMPLES = 16  # per segment for the turn check: ~6 mm apart on 100 mm segments


def segment_parameters(j: int, n: int | None, samples: int) -> np.ndarray:
    """The parameters (in knot units, U_i = i - 3) at which ``segment_basis`` samples segment j."""
    m = np.inf if n is None else float(n - 3)
    a, b = knot(j + 3, m), knot(j + 4, m)
    return a + (b - a) * np.linspace(0.0, 1.0, samples)


class BatchedRoutingEnv:
    """N routing episodes stepped together; no automatic reset (call ``reset(mask)`` on ends).

    table: the task diameter's ``PotentialTable`` (query, violations, rays, ray_range,
    max_potential); layout: the ``LayoutSpace`` (rho_min, rho_max) that sets the state scales
    unless ``scales`` is given (a loaded model's). tasks: episode i routes tasks[i % len].
    record_misses: also return the free points of arrivals that broke the table (``EpisodeEnds.misses``).
    """

    def __init__(
        self,
        table,
        layout,
        tasks: list[RoutingTask],
        num_envs: int,
        config: EnvConfig = EnvConfig(),
        reward_weights: RewardWeights = RewardWeights(),
        scales: StateScales | None = None,
        record_misses: bool = False,
    ) -> None:
        self.table = table
        self.record_misses = record_misses
        self.config = config
        self.reward_weights = reward_weights
        self.num_envs = num_envs
        self.scales = scales or StateScales.for_scene(layout, table, config)
        # The end: the end stub, after a lead-in point when config.arrival_lead_mm > 0.
        self.end_points = STUB_POINTS + (1 if config.arrival_lead_mm > 0.0 else 0)
        self.start = np.zeros((num_envs, STUB_POINTS, 3))
        self.end = np.zeros((num_envs, self.end_points, 3))
        self.goal = np.zeros((num_envs, 3))  # P_{t-2}
        self.approach = np.zeros((num_envs, 3))  # a_t, unit
        self.min_bend_radius = np.zeros(num_envs)
        self._turn_radius = np.zeros(num_envs)
        self.stub_length = np.zeros(num_envs)
        self.tasks = list(tasks)
        self.assign(np.arange(num_envs), [self.tasks[i % len(self.tasks)] for i in range(num_envs)])
        capacity = STUB_POINTS + self.end_points + config.max_steps
        self.points = np.zeros((num_envs, capacity, 3))
        self.weights = np.ones((num_envs, capacity))
        self.count = np.full(num_envs, STUB_POINTS)
        self.steps = np.zeros(num_envs, dtype=np.int64)
        self.arc_mm = np.zeros(num_envs)
        self.returns = np.zeros(num_envs)
        self.violations = np.zeros(num_envs, dtype=np.int64)
        self.sharpest = np.zeros(num_envs)  # largest dense-sample curvature so far, 1/mm
        k = config.dense_samples
        self._open_basis = np.stack([segment_basis(s, None, k) for s in range(4)])  # (4, K, 4)
        self._check_basis = np.stack([segment_basis(s, None, _CHECK_SAMPLES) for s in range(4)])
        self._rows = np.arange(num_envs)
        self._window = np.arange(4)

    # -- episode control ---------------------------------------------------------------------
    def assign(self, slots: np.ndarray, tasks: list[RoutingTask]) -> None:
        """Give episode slots their tasks (one each), effective at their next ``reset``: how a
        goal-conditioned policy is trained on a stream of tasks (``rl.engine_model``)."""
        slots = np.asarray(slots, dtype=np.int64)
        self.start[slots] = np.stack([t.start for t in tasks])
        stub = np.stack([t.end for t in tasks])  # (S, STUB_POINTS, 3)
        axis = stub[:, 1] - stub[:, 0]
        self.approach[slots] = axis / np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-12)
        if self.end_points > STUB_POINTS:
            lead = self._lead_in(stub[:, 0], self.approach[slots], np.linalg.norm(axis, axis=1))
            stub = np.concatenate([lead[:, None], stub], axis=1)
        self.end[slots] = stub
        self.goal[slots] = stub[:, 0]
        self.min_bend_radius[slots] = [t.min_bend_radius_mm for t in tasks]
        self._turn_radius[slots] = self.config.bend_margin * self.min_bend_radius[slots]  # 0: free
        # The start stub's straight span (ports.py): its length is in every route's arc length.
        self.stub_length[slots] = STRAIGHT_PER_SPACING * np.linalg.norm(
            self.start[slots, 1] - self.start[slots, 0], axis=1)

    _SLOT_ARRAYS = ("start", "end", "goal", "approach", "min_bend_radius", "_turn_radius", "stub_length", "points",
                    "weights", "count", "steps", "arc_mm", "returns", "violations", "sharpest", "_obs", "curve_end")

    def keep(self, rows: np.ndarray) -> None:
        """Go on with episode slots `rows` only (in that order; the others are dropped): a search
        that runs one episode per slot stops stepping the slots whose episode has ended."""
        for name in self._SLOT_ARRAYS:
            if hasattr(self, name):
                setattr(self, name, getattr(self, name)[rows])
        self.num_envs = len(rows)
        self._rows = np.arange(self.num_envs)

    def reset(self, mask: np.ndarray | None = None) -> np.ndarray:
        """Restart the episodes in mask (all if None) from the port points; returns obs (N, STATE_SIZE)
        (the rows not in mask are the state the last step returned)."""
        idx = self._rows if mask is None else np.flatnonzero(mask)
        self.points[idx, :STUB_POINTS] = self.start[idx]
        self.weights[idx] = 1.0
        self.count[idx] = STUB_POINTS
        self.steps[idx] = 0
        self.arc_mm[idx] = self.stub_length[idx]
        self.returns[idx] = 0.0
        self.violations[idx] = 0
        self.sharpest[idx] = 0.0
        if mask is None or not hasattr(self, "_obs"):
            return self.observe()
        obs = self._obs.copy()
        obs[idx] = self._state(self.points[idx, STUB_POINTS - 1], self.goal[idx], self.approach[idx])
        self._obs = obs
        return obs

    def current_point(self) -> np.ndarray:
        """P_a, the last control point of each episode, (N, 3) mm."""
        return self.points[self._rows, self.count - 1]

    def shortest_arrival_mm(self) -> np.ndarray:
        """(N,) mm: no arrival of each episode can be shorter than its arc so far plus the straight
        line from where its curve ends now to the end port (the curve's last control point)."""
        return self.arc_mm + np.linalg.norm(self.end[:, -1] - self.curve_end, axis=1)

    def bent_too_sharply(self) -> np.ndarray:
        """(N,) bool: the episode's curve already bends past the bend-radius rule (it stays unbendable)."""
        return self.sharpest * self.min_bend_radius > 1.0

    def observe(self) -> np.ndarray:
        """The state (Eq. 15, extended: module docstring) of every episode, (N, STATE_SIZE)."""
        self._obs = self._state(self.current_point(), self.goal, self.approach)
        return self._obs

    def _state(self, p: np.ndarray, goal: np.ndarray, approach: np.ndarray) -> np.ndarray:
        scale = self.scales.position_mm
        rays = self.table.rays(p) / self.scales.ray_range_mm
        if not self.config.cylindrical_frame:
            return np.concatenate([p / scale, (goal - p) / scale, approach, rays], axis=1)
        rho, theta = np.hypot(p[:, 0], p[:, 1]), np.arctan2(p[:, 1], p[:, 0])
        turn = np.angle(np.exp(1j * (np.arctan2(goal[:, 1], goal[:, 0]) - theta)))  # wrapped
        to_goal = np.column_stack([np.hypot(goal[:, 0], goal[:, 1]) - rho, rho * turn,
                                   goal[:, 2] - p[:, 2]])
        position = np.column_stack([rho, theta * scale / np.pi, p[:, 2]])
        local = np.einsum("nij,nj->ni", cylindrical_frame(p), approach)
        return np.concatenate([position / scale, to_goal / scale, local, rays], axis=1)

    def action_to_step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Map actions (N, 4) to the control point step (N, 3) mm and the weight (N,); with
        ``config.cylindrical_frame`` action[:3] is (radial, tangential, axial) at P_a."""
        a = np.clip(actions, -1.0, 1.0)
        w_min, w_max = self.config.weight_range
        weight = w_min * (w_max / w_min) ** ((a[:, 3] + 1.0) * 0.5)
        step = a[:, :3] * self.scales.max_step_mm
        if self.config.cylindrical_frame:
            step = np.einsum("nij,ni->nj", cylindrical_frame(self.current_point()), step)
        return step, weight

    # -- the transition ----------------------------------------------------------------------
    def step(self, actions: np.ndarray) -> StepResult:
        """Append one control point per episode, evaluate the new segment (and the closing
        segments where the target is reached), and return the rewards of Eq. 17-22."""
        n_env, rows, cfg = self.num_envs, self._rows, self.config
        delta, weight = self.action_to_step(actions)
        previous = self.points[rows, self.count - 1]
        if cfg.bend_margin > 0.0:
            delta = self._bendable(delta, weight)
        new = previous + delta
        d_before = np.linalg.norm(self.goal - previous, axis=1)
        d_after = np.linalg.norm(self.goal - new, axis=1)
        self.points[rows, self.count] = new
        self.weights[rows, self.count] = weight
        self.count += 1
        self.steps += 1
        arrived = d_after <= cfg.arrival_mm
        if cfg.closable_arrival and arrived.any():
            arrived[arrived] = self._closable(np.flatnonzero(arrived))
        closing = np.flatnonzero(arrived)
        open_count = self.count.copy()
        for k in range(self.end_points):  # append the end with weight 1
            self.points[closing, self.count[closing] + k] = self.end[closing, k]
            self.weights[closing, self.count[closing] + k] = 1.0
        self.count[closing] += self.end_points

        # Rows: the newest open segment of every episode, then one closing segment per end stub
        # point of each arriving episode. j = index of the segment's first control point.
        j_open = open_count - 4
        close_owner, close_j, close_basis = self._closing_rows(closing, open_count)
        owner = np.concatenate([rows, close_owner])
        j = np.concatenate([j_open, close_j])
        basis = np.concatenate([self._open_basis[np.minimum(j_open, 3)], close_basis])
        dense = self._evaluate(basis, owner, j)  # (M, K, 3)
        self.last_segments = (owner, j, dense)  # which segment each row is: tests compare with route_curve
        self.curve_end = dense[:n_env, -1]  # where each episode's curve ends so far (its open segment's end)
        chord = np.linalg.norm(np.diff(dense, axis=1), axis=2)  # (M, K-1)
        cum = np.concatenate([np.zeros((owner.size, 1)), np.cumsum(chord, axis=1)], axis=1)
        seg_len = cum[:, -1]

        # Global arc length at the start of each row's segment.
        start_arc = np.empty(owner.size)
        start_arc[:n_env] = self.arc_mm
        if closing.size:
            close_len = seg_len[n_env:].reshape(-1, self.end_points)
            before = np.cumsum(close_len, axis=1) - close_len
            start_arc[n_env:] = ((self.arc_mm[closing] + seg_len[closing])[:, None] + before).ravel()
        added = np.bincount(owner, weights=seg_len, minlength=n_env)
        self.arc_mm += added

        samples, sample_owner = self._resample(dense, cum, seg_len, start_arc, owner)
        potentials, violated = self.table.sample(samples)
        self.violations += np.bincount(sample_owner, weights=violated, minlength=n_env).astype(np.int64)

        terms = np.empty((n_env, 6))
        terms[:, 0] = rewards.progress(d_before, d_after)
        terms[:, 1] = rewards.segment_length(added)
        terms[:, 2], terms[:, 3] = rewards.potential_terms(
            potentials, sample_owner, n_env, float(self.table.max_potential))
        terms[:, 4] = rewards.arrival(d_after, cfg.arrival_mm) * arrived
        curvature = rewards.discrete_curvature(dense)
        terms[:, 5] = rewards.bend_excess(dense, owner, n_env, self.min_bend_radius, curvature)
        np.maximum.at(self.sharpest, owner, curvature[0].max(axis=1))
        reward = rewards.total_reward(terms, self.reward_weights)
        self.returns += reward

        truncated = ~arrived & (self.steps >= cfg.max_steps)
        ends = self._episode_ends(arrived, truncated, open_count)
        return StepResult(self.observe(), reward, terms, arrived, truncated, ends)

    def _closing_rows(self, closing: np.ndarray, open_count: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(owner, j, basis (R, K, 4)) of the closing segments of episodes `closing` whose end stub
        follows control point open_count - 1: one segment per end stub point, in order."""
        k = self.config.dense_samples
        n_end = self.end_points
        owner = np.repeat(closing, n_end)
        j_close = (open_count[closing] - 4)[:, None] + np.arange(1, n_end + 1)  # (C, S)
        basis = np.empty((owner.size, k, 4))
        n_closed = open_count[closing] + n_end
        for c in range(n_end):
            end_key = np.minimum(n_closed - 4 - j_close[:, c], 3)  # ..., 2, 1, 0
            start_key = np.minimum(j_close[:, c], 3)
            for s in np.unique(start_key):
                sel = np.flatnonzero(start_key == s)
                basis[n_end * sel + c] = segment_basis(int(s), int(end_key[sel[0]]), k)
        return owner, j_close.ravel(), basis

    def _lead_in(self, first: np.ndarray, approach: np.ndarray, spacing: np.ndarray) -> np.ndarray:
        """(S, 3) lead-in points on the end stubs' axes before their first points `first`: as
        far out as ``config.arrival_lead_mm`` while the axis there is clean in the table (a port
        right behind an accessory gets a shorter lead), never nearer than one stub spacing."""
        tries = np.linspace(1.0, 0.0, 5)[:, None] * (self.config.arrival_lead_mm - spacing) + spacing
        samples = np.linspace(0.0, 1.0, 12)
        chosen = spacing.copy()
        for length in tries[::-1]:  # shortest first: each clean one overrides the shorter
            points = first[:, None] - (length[:, None] * samples[None, :])[..., None] * approach[:, None]
            clean = ~self.table.violations(points.reshape(-1, 3)).reshape(len(first), -1).any(axis=1)
            chosen = np.where(clean & (length >= chosen), length, chosen)
        return first - chosen[:, None] * approach

    def _closable(self, candidates: np.ndarray) -> np.ndarray:
        """(C,) bool: closing episodes `candidates` (whose new point is in the arrival sphere)
        into their end stubs keeps every closing segment within the bend-radius rule (the
        dense samples, as ``EpisodeEnds.clean`` judges). Writes the stubs past ``count``,
        where a confirmed arrival puts them anyway."""
        for k in range(self.end_points):
            self.points[candidates, self.count[candidates] + k] = self.end[candidates, k]
            self.weights[candidates, self.count[candidates] + k] = 1.0
        owner, j, basis = self._closing_rows(candidates, self.count)
        kappa = rewards.discrete_curvature(self._evaluate(basis, owner, j))[0].max(axis=1)
        sharpest = kappa.reshape(-1, self.end_points).max(axis=1)
        return sharpest * self.min_bend_radius[candidates] <= 1.0

    def _bendable(self, delta: np.ndarray, weight: np.ndarray) -> np.ndarray:
        """The steps (N, 3), each turned from the previous polygon leg toward its own direction
        by the largest fraction of its turn (`_TURN_FRACTIONS`) whose new open segment keeps its
        curvature within 1 / (bend_margin x the bend-radius rule); straight on if none does."""
        rows, count = self._rows, self.count
        previous = self.points[rows, count - 1]
        leg = previous - self.points[rows, count - 2]
        length = np.linalg.norm(delta, axis=1)
        d = leg / np.maximum(np.linalg.norm(leg, axis=1), 1e-12)[:, None]
        e = delta / np.maximum(length, 1e-12)[:, None]
        cos = np.clip(np.einsum("ij,ij->i", d, e), -1.0, 1.0)
        side = e - cos[:, None] * d
        side_norm = np.linalg.norm(side, axis=1)
        fallback = np.cross(d, np.eye(3)[np.argmin(np.abs(d), axis=1)])
        side = np.where(side_norm[:, None] > 1e-9, side / np.maximum(side_norm, 1e-12)[:, None],
                        fallback / np.maximum(np.linalg.norm(fallback, axis=1, keepdims=True), 1e-12))
        # the new open segment over the last three points and each candidate (batched_env docs)
        window = self.points[rows[:, None], (count - 3)[:, None] + np.arange(3)]  # (N, 3, 3)
        w = np.concatenate([self.weights[rows[:, None], (count - 3)[:, None] + np.arange(3)],
                            weight[:, None]], axis=1)  # (N, 4)
        basis = self._check_basis[np.minimum(count - 3, 3)] * w[:, None, :]  # (N, K, 4)
        fixed = np.einsum("nkc,ncd->nkd", basis[..., :3], window)  # (N, K, 3)
        angle = np.arccos(cos)

        def turned(sel: np.ndarray, fractions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            """The steps of rows sel turned by each fraction (n, F, 3), and whether each fits (n, F)."""
            turn = angle[sel, None] * fractions[None, :]
            candidates = length[sel, None, None] * (np.cos(turn)[..., None] * d[sel, None] +
                                                    np.sin(turn)[..., None] * side[sel, None])
            points = (fixed[sel, None] + basis[sel, None, :, 3:] * (previous[sel, None] + candidates)[:, :, None]) \
                / basis[sel].sum(axis=2)[:, None, :, None]  # (n, F, K, 3)
            fits = rewards.discrete_curvature(points)[0].max(axis=-1) * self._turn_radius[sel, None] <= 1.0
            return candidates, fits

        # The whole turn first: most steps fit, and only the others try the smaller fractions.
        whole, fits = turned(rows, _TURN_FRACTIONS[:1])
        out = whole[:, 0]
        tight = np.flatnonzero(~fits[:, 0])
        if tight.size:
            candidates, fits = turned(tight, _TURN_FRACTIONS[1:])
            choice = np.where(fits.any(axis=1), np.argmax(fits, axis=1), len(_TURN_FRACTIONS) - 2)
            out[tight] = candidates[np.arange(tight.size), choice]
        free = (self._turn_radius <= 0.0) | (length < 1e-9) | (np.linalg.norm(leg, axis=1) < 1e-9)
        out[free] = delta[free]
        return out

    def _evaluate(self, basis: np.ndarray, owner: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Points (M, K, 3) of segments j of episodes owner, from basis (M, K, 4)."""
        idx = j[:, None] + self._window  # (M, 4)
        ctrl = self.points[owner[:, None], idx]  # (M, 4, 3)
        w = self.weights[owner[:, None], idx]  # (M, 4)
        bw = basis * w[:, None, :]  # (M, K, 4)
        homogeneous = np.matmul(bw, ctrl)  # (M, K, 3)
        return homogeneous / bw.sum(axis=2, keepdims=True)

    def _resample(self, dense, cum, seg_len, start_arc, owner):
        """Interpolate each segment at the global arc lengths k * Delta l in [start, start + len).

        Returns sample points (S, 3) and the episode index of each (S,).
        """
        step = self.config.sample_mm
        first = np.ceil(start_arc / step - 1e-9) * step - start_arc  # local arc of the first sample
        count = np.where(seg_len > first, np.ceil((seg_len - first) / step - 1e-9), 0).astype(np.int64)
        count = np.maximum(count, 0)
        total = int(count.sum())
        row = np.repeat(np.arange(owner.size), count)
        offset = np.arange(total) - np.repeat(np.cumsum(count) - count, count)
        target = first[row] + step * offset  # local arc, (S,)
        k = dense.shape[1]
        # Search each sample's chord interval in its own row: rows are offset so the flattened
        # cumulative lengths stay sorted and one searchsorted serves all rows.
        lift = (np.arange(owner.size) * (cum[:, -1].max() + 1.0 + step))[:, None]
        flat = (cum + lift).ravel()
        pos = np.searchsorted(flat, target + lift[row, 0], side="right") - 1
        span = np.clip(pos - row * k, 0, k - 2)
        c0 = cum[row, span]
        c1 = cum[row, span + 1]
        frac = np.clip((target - c0) / np.maximum(c1 - c0, 1e-12), 0.0, 1.0)
        p0 = dense[row, span]
        p1 = dense[row, span + 1]
        return p0 + frac[:, None] * (p1 - p0), owner[row]

    def _episode_ends(self, arrived, truncated, open_count) -> EpisodeEnds:
        ended = np.flatnonzero(arrived | truncated)
        table_clean = arrived[ended] & (self.violations[ended] == 0)
        bendable = self.sharpest[ended] * self.min_bend_radius[ended] <= 1.0
        is_clean = table_clean & bendable
        lead = self.end_points - STUB_POINTS  # a lead-in point is a free point of the route

        def free(e: int) -> tuple[np.ndarray, np.ndarray]:
            return (self.points[e, STUB_POINTS:open_count[e] + lead].copy(),
                    self.weights[e, STUB_POINTS:open_count[e] + lead].copy())

        routes = [(int(e), *free(e), bool(b)) for e, b in zip(ended[table_clean], bendable[table_clean])]
        missed = ended[arrived[ended] & ~table_clean] if self.record_misses else ended[:0]
        misses = [(int(e), *free(e), int(self.violations[e])) for e in missed]
        return EpisodeEnds(
            env=ended,
            returns=self.returns[ended].copy(),
            arrived=arrived[ended],
            violations=self.violations[ended].copy(),
            clean=is_clean,
            length_mm=self.arc_mm[ended].copy(),
            steps=self.steps[ended].copy(),
            routes=routes,
            misses=misses,
        )
