"""Hyperparameters of the SLPR agent, one documented dataclass per layer, loaded from YAML.

Defaults are Table 1 of the paper except where a measured trap requires otherwise (see
``configs/slpr.yaml`` for the justification of each deviation; ``configs/slpr-paper.yaml`` is the
paper's values as a named preset for comparison).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml


class ConfigError(ValueError):
    """A hyperparameter file or override the user can fix; str() names the file, key and reason."""


@dataclass(frozen=True)
class RewardWeights:
    """Weights mu_1..mu_6 of Eq. 22 (R = sum mu_k R_k; mu_6 beyond the paper).

    progress (R1, per mm towards P_{t-2}), length (R2, per mm of new segment), violation (R3, per
    unit of negative sample potential), potential (R4, mean non-negative potential minus max(P_e)),
    arrival (R5, once on reaching the target), bend (R6, beyond the paper: minus the bend excess
    of the new segments, `rewards.bend_excess`, so the policy learns bends the tube can take; 0 in
    the paper's preset).
    """

    progress: float = 0.01
    length: float = 0.002
    violation: float = 0.5
    potential: float = 1.0
    arrival: float = 10.0
    bend: float = 0.05

    def as_array(self) -> tuple[float, float, float, float, float, float]:
        return (self.progress, self.length, self.violation, self.potential, self.arrival, self.bend)


@dataclass(frozen=True)
class EnvConfig:
    """The routing MDP (Eq. 15-16).

    max_steps: steps per episode before truncation (paper 20; 30 by default, see slpr.yaml).
    max_step_mm: bound of each of dx, dy, dz (action[:3] * max_step_mm); 100 mm as in the prototype,
      equal to the arrival threshold so a step cannot overshoot the arrival sphere by much.
      None scales it with the layout space: (rho_max - rho_min) / 4.
    weight_range: [w_min, w_max] of a new control point's weight; action[3] in [-1, 1] maps
      log-uniformly onto it, so action 0 is weight sqrt(w_min * w_max) (1.0 for [0.5, 2.0]).
    arrival_mm: d_max of Eq. 21 (Table 1: 100 mm).
    sample_mm: Delta l, arc-length sampling interval of the potential (Table 1: 5 mm).
    dense_samples: parameter samples per curve segment for the chord-length arc-length estimate
      from which the Delta l samples are interpolated (64: chord error < 0.01% on 100 mm segments).
    bend_margin: beyond the paper: each step is turned toward the previous control polygon leg
      just enough that the curvature at their joint (``batched_env.joint_curvature``) stays below
      1 / (bend_margin x the bend-radius rule), so every route the policy draws can be bent (the
      joint estimate is approximate, hence the margin); 0 keeps the paper's free steps.
    closable_arrival: beyond the paper: a step into the arrival sphere arrives (Eq. 21, and its
      reward R5) only if the curve closes into the end stub within the bend-radius rule;
      otherwise the episode goes on. Off for one pipe (its policy learns the one approach); on
      for an engine policy (``rl.pretrain``), which arrived bendably on 4% of random tasks
      without it: the closing bend into the end stub was the sharp one.
    arrival_lead_mm: beyond the paper: the goal of the state, the progress reward and the
      arrival is this far before P_{t-2} on the end stub's axis, so a route arrives lined up
      with the stub and the closing bend is gentle (0: P_{t-2}, the paper's).
    cylindrical_frame: beyond the paper: state and step in the annulus' local (radial,
      tangential, axial) frame (``batched_env``); the paper's Cartesian frame when false.
    """

    max_steps: int = 30
    max_step_mm: float | None = 100.0
    weight_range: tuple[float, float] = (0.5, 2.0)
    arrival_mm: float = 100.0
    sample_mm: float = 5.0
    dense_samples: int = 64
    bend_margin: float = 1.25
    closable_arrival: bool = False
    arrival_lead_mm: float = 0.0
    cylindrical_frame: bool = False


@dataclass(frozen=True)
class PPOConfig:
    """PPO (Eq. 12-14), CleanRL's continuous-action layout.

    num_envs parallel episodes collect rollout_steps steps each per update; the batch is split into
    minibatches for update_epochs passes. Separate Adam optimizers for actor and critic (Table 1
    gives separate learning rates). torch_threads: intra-op threads while training (1: the small
    networks gain nothing from a second thread on 2 cores, and parallel runs do not fight).
    min_log_std: a floor on the actor's log std, kept after every update (None: none). An
    engine-level policy needs it: trained long, its spread collapses and the detours a
    best-of-K search samples around an accessory next to a port are no longer drawn.
    """

    num_envs: int = 32
    rollout_steps: int = 16
    gamma: float = 0.9
    gae_lambda: float = 0.98
    clip: float = 0.2
    actor_lr: float = 1e-4
    critic_lr: float = 5e-4
    update_epochs: int = 4
    minibatches: int = 2
    hidden_layers: int = 2
    hidden_size: int = 256
    init_log_std: float = -0.5
    min_log_std: float | None = None
    entropy_coef: float = 0.0
    max_grad_norm: float = 0.5
    normalize_advantages: bool = True
    anneal_lr: bool = False
    torch_threads: int = 1


@dataclass(frozen=True)
class PolishConfig:
    """Route polishing after training (beyond the paper): shorten the chosen route under the rules.

    enabled: polish at all. budget_ms: work (ms on the reference machine, 2 cores: counted by
      ``polish._Clock`` from the evaluations and judgements made, not timed, so that a seed gives
      the same route on every run and machine; a slower one takes longer) the shortening and the
      point dropping may take; the exact check of the result comes on top (one check, 5-20 ms on 2 cores; a few
      more only when it fails). 300 ms gave lengths on par with the former Powell polish (1-5 s)
      on the default scene (benchmarks/bench_polish.py); 250 ms since screen_ms picks the start
      (it has a head start then), so that an engine policy's answer stays within about a second;
      150 ms since the table test of a sample is one lookup (`PotentialTable.violations` with a
      margin: about twice the evaluations a millisecond) and slpr polishes a second start, the
      grid path's (``grid_path``); 120 ms since slpr tightens its route after (tighten_ms); 80 ms
      since slpr polishes a third start, the straight line's between the port stubs
      (``nurbs_fit.line_start``; see screen_ms). Every method's polish has this budget.
    max_evaluations: route shapes the shortening may evaluate (the optimizer evaluates them in
      batches: a line search is a dozen, a compass step eight per free point).
    violation_penalty_mm: length penalty per table violation sample (mm), far above any gain.
    bend_penalty: length penalty (mm) per mm of bend excess (``rewards.bend_excess``: arc where the
      curvature passes 1 / (bend_margin x the bend-radius rule), weighted by the excess ratio).
    drop_points: then remove free control points one at a time while the re-polished route stays
      within drop_tolerance (relative) of the length before the removal, with no more table
      violations or bend excess past the rule: fewer control points is fewer bends to make
      (manufacturability); the exact check judges the end result. drop_tries:
      removals tried per round (cheapest first); drop_evaluations: shapes per tried removal.
    screen_ms: work (reference ms, as budget_ms) to choose among several starts before polishing them
      (``polish.rank_starts``: successive halving on the polish objective); 0 keeps their order.
      Measured on the default engine (22 new tasks, engine model, seeds 0-2, with budget_ms 250;
      off: 300): 21, 19, 20 routes within 3% of the last version's per-pipe training where
      polishing the shortest valid arrival made 19, 17, 18; median planning time 0.63-0.65 s
      against 0.59-0.60 s. With the one-lookup table test and the grid start, the same 22 tasks
      in one run each (screen_ms / budget_ms): 100 / 150 19,057 mm in all, median 0.64 s;
      150 / 150 18,981 mm, 0.71 s; 200 / 200 18,923 mm, 0.85 s; without the grid start 200 / 200
      19,237 mm, 0.58 s. The longer screenings mostly found new-27-0's 1030 mm way (1081-1106 mm
      at 100-150 ms); 100 / 150 keeps the service's median goal under a second. With the line
      start polished too (22 tasks, seeds 0 and 1, the same hour; with tighten_ms 60): 100 / 120
      18,721 and 18,690 mm, median 0.82 s; 60 / 100 18,693 and 18,716 mm, median 0.72 s, where
      100 / 120 without the line start made 18,684 and 19,108 mm, median 0.68 s (new-19-4 1305 mm
      on seed 1; the line start: 978 mm), and 17 and 16 routes shorter than BIT* against 18 and 18.
      In a slower hour: 100 / 120 without it 18,870 and 19,216 mm, median 0.79 / 0.80 s; 60 / 80
      with it 18,787 and 18,818 mm, 0.82 / 0.81 s; 40 / 70 18,824 and 18,886 mm, 0.76 / 0.77 s.
    shortcuts: runs of free control points a start may have cut out before it is screened
      (``polish._shortcuts``: those that shorten the control polygon most; the best by the
      objective is screened beside the start when it lowers the objective by 5% and breaks the
      table no more); 0: none. Measured on the default engine (22 new tasks, engine model):
      17-18 within 3% of per-pipe training where none made 16, median planning time +17 ms.
    tighten_ms: work (reference ms, as budget_ms) for which slpr's chosen route is shortened further against the table's
      estimated zones, not its bounds (``polish.tighten_route``; the exact check judges the
      result, and the route stays as it was if that fails); 0: not at all. Measured on the
      default engine (22 new tasks, engine model, seeds 0 and 1, the same hour): 18,981 and 19,447
      mm in all without it (budget_ms 150), 18,841 and 19,204 mm with 60 ms (budget_ms 120), the
      median planning time 0.76 s / 0.76 s against 0.75 s / 0.79 s; the routes' least clearance
      to an obstacle went from 19-31 mm to 7-12 mm where the rule's gap is 5 mm.
    """

    enabled: bool = True
    budget_ms: float = 80.0
    max_evaluations: int = 3000
    violation_penalty_mm: float = 1000.0
    bend_penalty: float = 200.0
    bend_margin: float = 1.05
    drop_points: bool = True
    drop_tolerance: float = 0.02
    drop_tries: int = 3
    drop_evaluations: int = 1500
    screen_ms: float = 60.0
    shortcuts: int = 8
    tighten_ms: float = 60.0


@dataclass(frozen=True)
class AgentConfig:
    """Everything a routing run needs: training budget, MDP, reward, PPO, polishing.

    episodes: completed training episodes (Table 1: 5000). candidates: shortest clean routes seen in
    training kept for the exact check (verified shortest first until one passes). patience: beyond
    the paper, training stops early once a clean route exists and none shorter came for this many
    episodes (0: always all episodes).
    """

    episodes: int = 5000
    candidates: int = 8
    patience: int = 1500
    env: EnvConfig = field(default_factory=EnvConfig)
    reward: RewardWeights = field(default_factory=RewardWeights)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    polish: PolishConfig = field(default_factory=PolishConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_SECTIONS = {"env": EnvConfig, "reward": RewardWeights, "ppo": PPOConfig, "polish": PolishConfig}


def config_from_dict(data: dict[str, Any], source: str = "<dict>") -> AgentConfig:
    """Build an AgentConfig from nested plain data; unknown keys and bad types are ConfigError."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping of sections, got {type(data).__name__}")
    top: dict[str, Any] = {}
    for key, value in data.items():
        if key in _SECTIONS:
            top[key] = _build(_SECTIONS[key], value, f"{source}: {key}")
        elif key in ("episodes", "candidates", "patience"):
            top[key] = _coerce(int, value, f"{source}: {key}")
        else:
            known = ", ".join(["episodes", "candidates", "patience", *_SECTIONS])
            raise ConfigError(f"{source}: unknown key '{key}' (known: {known})")
    config = AgentConfig(**top)
    _validate(config, source)
    return config


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> AgentConfig:
    """Load a hyperparameter YAML file (sections env, reward, ppo, polish) plus dotted overrides.

    path None: the shipped defaults (the dataclass defaults, mirrored by configs/slpr.yaml).
    overrides: e.g. {"episodes": 100, "ppo.num_envs": 32}, applied on top of the file.
    """
    data: dict[str, Any] = {}
    source = "defaults" if path is None else str(path)
    if path is not None:
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except OSError as error:
            raise ConfigError(f"{path}: cannot read the hyperparameter file ({error.strerror})") from error
        except yaml.YAMLError as error:
            raise ConfigError(f"{path}: not valid YAML ({error})") from error
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping of sections at the top level")
    for dotted, value in (overrides or {}).items():
        node = data
        *parents, leaf = dotted.split(".")
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"{source}: override '{dotted}': '{part}' is not a section")
        node[leaf] = value
    return config_from_dict(data, source)


def _build(cls: type, value: Any, where: str) -> Any:
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(value).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, item in value.items():
        if key not in fields:
            raise ConfigError(f"{where}: unknown key '{key}' (known: {', '.join(fields)})")
        default = getattr(cls(), key)
        if isinstance(default, bool):
            kwargs[key] = _coerce(bool, item, f"{where}.{key}")
        elif isinstance(default, int):
            kwargs[key] = _coerce(int, item, f"{where}.{key}")
        elif isinstance(default, tuple):
            if not isinstance(item, (list, tuple)) or len(item) != len(default):
                raise ConfigError(f"{where}.{key}: expected a list of {len(default)} numbers")
            kwargs[key] = tuple(_coerce(float, x, f"{where}.{key}") for x in item)
        elif item is None:
            kwargs[key] = None
        else:
            kwargs[key] = _coerce(float, item, f"{where}.{key}")
    return cls(**kwargs)


def _coerce(kind: type, value: Any, where: str) -> Any:
    if kind is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if kind is int and float(value) != int(value):
        raise ConfigError(f"{where}: expected a whole number, got {value!r}")
    return kind(value)


def _validate(config: AgentConfig, source: str) -> None:
    checks = [
        (config.episodes >= 0, "episodes must be >= 0"),
        (config.candidates >= 1, "candidates must be >= 1"),
        (config.env.max_steps >= 1, "env.max_steps must be >= 1"),
        (config.env.max_step_mm is None or config.env.max_step_mm > 0, "env.max_step_mm must be > 0"),
        (0 < config.env.weight_range[0] <= config.env.weight_range[1],
         "env.weight_range must be [w_min, w_max] with 0 < w_min <= w_max"),
        (config.env.arrival_mm > 0, "env.arrival_mm must be > 0"),
        (config.env.sample_mm > 0, "env.sample_mm must be > 0"),
        (config.env.dense_samples >= 2, "env.dense_samples must be >= 2"),
        (config.ppo.num_envs >= 1, "ppo.num_envs must be >= 1"),
        (config.ppo.rollout_steps >= 1, "ppo.rollout_steps must be >= 1"),
        (0 <= config.ppo.gamma <= 1, "ppo.gamma must be in [0, 1]"),
        (0 <= config.ppo.gae_lambda <= 1, "ppo.gae_lambda must be in [0, 1]"),
        (config.ppo.minibatches >= 1, "ppo.minibatches must be >= 1"),
        (config.ppo.actor_lr > 0 and config.ppo.critic_lr > 0, "ppo learning rates must be > 0"),
        (config.polish.budget_ms > 0, "polish.budget_ms must be > 0"),
        (config.polish.screen_ms >= 0, "polish.screen_ms must be >= 0"),
        (config.polish.shortcuts >= 0, "polish.shortcuts must be >= 0"),
        (config.polish.max_evaluations >= 1 and config.polish.drop_evaluations >= 1,
         "polish.max_evaluations and polish.drop_evaluations must be >= 1"),
        (config.polish.drop_tolerance >= 0, "polish.drop_tolerance must be >= 0"),
    ]
    for ok, reason in checks:
        if not ok:
            raise ConfigError(f"{source}: {reason}")
