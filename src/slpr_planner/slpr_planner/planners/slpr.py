"""`slpr`: self-learning pipe routing (Zhang et al., "Self-Learning-Based Optimization for Free-form
Pipe Routing in Aeroengine with Dynamic Design Environment", Sections 3.2 and 4.4).

PPO trains a routing policy for the task on the potential table (``slpr_planner.rl.agent``), the
better of the best clean training route and the final policy's route is polished for length
(``slpr_planner.polish``, beyond the paper) and judged by the shared evaluation. Deviations from the paper
(reward weight mu_3, step limit, best-route tracking, polishing) are documented in
configs/slpr.yaml and ``rl.config``. Fine-tuning on a design change: ``from_model`` (a directory
written with ``save_model``) plus a small ``episodes``; ``episodes=0`` applies the old policy.

With ``engine_model`` (a directory written by `slpr pretrain`, ``rl.engine_model``) nothing is
trained per pipe unless it must be: ``rollouts`` samples of the engine policy, the most promising
of their arrivals polished (``polish.rank_starts``; the ``polish_routes`` first, the shortest valid
result kept; ``rl.engine_routing``), and beside them two geometric starts, each polished on its
own (every slpr plan: the ways round the proposal's starts may all miss; in a forked child on
the second core while the search runs, ``GeometricStarts``): the shortest way round
on a grid (``grid_path``) and the straight line between the port stubs, which the polish pushes
out of the obstacles it crosses (``nurbs_fit.line_start``; pipe-13 1159-1165 -> 1130-1134 mm,
BIT* 1142-1166 mm), the shortest valid one then tightened (``polish.tighten_route``: past the
table's bounds, judged again). The failed polishes a few mm short of their rules descend past the
table's bounds too (``polish.rescue_route``: a route squeezed beside a neighbour, whose bounds
left it no room to bend open), those shorter than the valid route beside it and all of them when
none is valid (`SlprPlanner._rescued`); only when none of them is valid, a
search of WIDER_SEARCH times the rollouts on other samples, then a fine-tune of
``finetune_episodes`` from the engine policy, and
when that finds nothing valid either, the pipe trained alone as without an engine model. With
``fallbacks=False`` the search and its polish are all (a layout's quick try: a task that other
pipes block is found by its probe and ripped up in about a second, not after the slow fallbacks).
The port stubs joined with no free control point (the `straight` tube) are judged first: valid and
as long as the port distance (facing ports on a free line), they are the shortest route there is
and no search runs; valid otherwise, they are kept when the search's route is not shorter
(measured on the default engine: 3 of 9 searches of a 323 mm straight pipe came out 620-809 mm).
"""
from __future__ import annotations

import math
import time
from pathlib import Path

from slpr_planner.planners.base import (NoValidRouteFound, PlanningCancelled,
                                        register_planner)
from slpr_planner.route import Route

SHAPE_TRIES = 3  # ranked starts polished at most while none comes out valid (the first valid one is taken)
ON_LINE_MM = 0.01  # a valid straight tube this close to the port distance is the shortest route there is
WIDER_SEARCH = 4  # the first fallback of an engine search that found nothing valid: this many times the rollouts
# a failed polish rescued past the table's bounds (`polish.rescue_route`) is taken when at most this many
# times the shortest failed polish: a guard (not tuned) against taking a long detour where moving a pipe
# would do (a goal's quick plan that fails moves its blockers: pipe-11 of the service benchmark, whose
# valid detours came out 1930-3498 mm, got 1238 mm when pipe-3 was moved)
RESCUE_LONGER = 1.1


def _port_distance(task) -> float:
    return math.dist(task.start.point, task.target.point)


class SlprPlanner:
    """Options: config (AgentConfig, or a YAML path such as configs/slpr-paper.yaml; default the
    shipped defaults), overrides (dotted keys, e.g. {"ppo.num_envs": 32}), seed, episodes (None:
    the config's), from_model / save_model (checkpoint directories), training_csv (write the
    training curve), recording (a rerun RecordingStream to log the curve to), polish (None: the
    config's), training_progress (called with each TrainingProgress: the ROS action feedback),
    engine_model (an engine model directory; loaded once, checked against each environment),
    rollouts (K samples per task with it), finetune_episodes (when none of them is valid),
    polish_routes (the first routes of the ranked starts polished in full, the shortest valid
    result kept), fallbacks
    (False: no fine-tune and no training alone when the rollouts find nothing valid),
    grid_start (also polish the grid path's start, ``grid_path``, and keep the shorter valid
    route), line_start (also the straight line's between the port stubs, ``nurbs_fit.line_start``;
    both False: the proposal's starts alone), searched (True: this search, as a quick plan with
    the same seed, already found nothing valid on this environment: start at the fallbacks, since
    repeating it would find the same; with fallbacks False, the wider search is then all),
    parallel_starts (True: the geometric starts are polished in a forked child beside the search
    or training, ``GeometricStarts``; False: after it, in this process, as planners that already
    share the cores want). With an engine model, from_model is not used (a re-route after a change searches the engine
    policy again; the routing service offers a task's saved model to every method that takes
    one), and episodes only bounds the last resort: training the pipe alone when the fine-tune
    found nothing valid either."""

    name = "slpr"

    def __init__(self, config=None, overrides: dict | None = None, seed: int = 0,
                 episodes: int | None = None, from_model: str | Path | None = None,
                 save_model: str | Path | None = None, training_csv: str | Path | None = None,
                 recording=None, polish: bool | None = None, training_progress=None,
                 engine_model: str | Path | None = None, rollouts: int = 256,
                 finetune_episodes: int = 1500, polish_routes: int = 1, fallbacks: bool = True,
                 grid_start: bool = True, line_start: bool = True, searched: bool = False,
                 parallel_starts: bool = True) -> None:
        from dataclasses import replace

        from slpr_planner.rl.config import AgentConfig, load_config

        if not isinstance(config, AgentConfig):
            config = load_config(config, overrides)
        elif overrides:
            raise ValueError("pass overrides with a config file path, not with an AgentConfig")
        if polish is not None:
            config = replace(config, polish=replace(config.polish, enabled=bool(polish)))
        self.config: AgentConfig = config
        self.seed = int(seed)
        self.episodes = episodes
        self.from_model = from_model
        self.save_model = save_model
        self.training_csv = training_csv
        self.recording = recording
        self.training_progress = training_progress
        self.last_result = None  # the TrainResult of the last plan (curve, timings, checkpoint)
        self.engine_model = engine_model
        self.rollouts = int(rollouts)
        self.finetune_episodes = int(finetune_episodes)
        self.polish_routes = int(polish_routes)
        self.fallbacks = bool(fallbacks)
        self.grid_start = bool(grid_start)
        self.line_start = bool(line_start)
        self.searched = bool(searched)
        self.parallel_starts = bool(parallel_starts)

    def engine_policy(self, environment):
        """The engine policy of ``engine_model`` (loaded once per process, as a planner is made
        per goal) with its cached tables loaded into environment; CheckpointError when it was
        pretrained for another engine."""
        from slpr_planner.rl.engine_routing import load_policy

        engine = load_policy(self.engine_model)
        engine.model.check_compatible(environment, self.engine_model)
        engine.model.load_tables(self.engine_model, environment)
        return engine

    def create_plan(self, task, environment, *, cancel_checker=lambda: False,
                    progress=None) -> Route:
        from slpr_planner.rl.agent import train_route

        started = time.perf_counter()
        total = self.config.episodes if self.episodes is None else int(self.episodes)

        def report(p) -> None:
            if self.training_progress is not None:
                self.training_progress(p)
            if progress is not None:
                clean = "-" if p.best_clean_length_mm is None else f"{p.best_clean_length_mm:.0f} mm"
                progress(f"episode {p.episodes}/{p.total_episodes}, best return "
                         f"{p.best_return:.2f}, clean {100 * p.clean_success_rate:.0f}%, "
                         f"best clean {clean}", p.episodes / max(p.total_episodes, 1))

        if self.engine_model is None:
            with self._geometric_starts(task, environment) as geometric:
                result = train_route(environment, task, self.config, self.seed, total, self.from_model,
                                     report, cancel_checker)
                route = self._finish(result, task, environment, cancel_checker, geometric)
        else:
            engine = self.engine_policy(environment)
            straight = self._straight(task, environment)
            if straight.success and straight.metrics.length <= _port_distance(task) + ON_LINE_MM:
                straight.metrics.time_s = time.perf_counter() - started
                return straight  # the ports face each other on a free line: no route is shorter
            with self._geometric_starts(task, environment) as geometric:
                result, route = self._engine_plan(task, environment, engine, straight, geometric, total,
                                                  report, progress, cancel_checker)
        self.last_result = result
        if self.save_model is not None and route.success and result is not None and result.checkpoint is not None:
            # Only a model that produced a valid route replaces what is there: a failed or
            # cancelled fine-tune must not overwrite the model the next fine-tune starts from.
            # A search with the engine model trained nothing for the task: nothing to save.
            result.checkpoint.save(self.save_model)
        route.metrics.time_s = time.perf_counter() - started
        return route

    def _engine_plan(self, task, environment, engine, straight: Route, geometric: GeometricStarts, total: int,
                     report, progress, cancel_checker):
        """(result, route) of a plan with the engine model: the search, then its fallbacks while
        nothing is valid (see the module doc)."""
        from slpr_planner.rl.agent import train_route

        result = route = None
        if not self.searched:
            # a valid straight tube is already a route to beat: no more batches for too few clean arrivals
            result = engine.search_route(environment, task, self.rollouts, self.seed,
                                         check=not self.config.polish.enabled,
                                         **({"min_clean": 0} if straight.success else {}))
            route = self._finish(result, task, environment, cancel_checker, geometric, required=False)
        if straight.success and (route is None or not route.success
                                 or straight.metrics.length < route.metrics.length):
            route = straight
        if route is None and not (self.fallbacks or self.searched):
            raise NoValidRouteFound(f"none of {self.rollouts} rollouts of the engine policy reached the "
                                    f"target (fallbacks off)")
        if (self.fallbacks or self.searched) and (route is None or not route.success):
            # first fallback: a wider search on other samples (about a second), then the fine-tune
            if progress is not None:
                progress(f"no valid route among the first rollouts: {WIDER_SEARCH * self.rollouts} more", 0.0)
            result = engine.search_route(environment, task, WIDER_SEARCH * self.rollouts, self.seed + 1,
                                         check=not self.config.polish.enabled, min_clean=0)
            route = self._finish(result, task, environment, cancel_checker, geometric, required=False) or route
        if route is None and not self.fallbacks:
            raise NoValidRouteFound(f"none of {WIDER_SEARCH * self.rollouts} more rollouts of the engine "
                                    f"policy reached the target (fallbacks off)")
        if self.fallbacks and (route is None or not route.success):
            if progress is not None:
                progress(f"no valid route among the rollouts: fine-tuning the "
                         f"engine policy for {self.finetune_episodes} episodes", 0.0)
            result = engine.finetune_route(environment, task, self.finetune_episodes,
                                           self.seed, report, cancel_checker)
            route = self._finish(result, task, environment, cancel_checker, geometric, required=False)
        if self.fallbacks and (route is None or not route.success):
            if progress is not None:
                progress("the fine-tune found no valid route either: training this pipe "
                         "alone", 0.0)
            result = train_route(environment, task, self.config, self.seed, total, None,
                                 report, cancel_checker)
            route = self._finish(result, task, environment, cancel_checker, geometric)
        return result, route

    def _finish(self, result, task, environment, cancel_checker, geometric: GeometricStarts,
                required: bool = True) -> Route | None:
        """The route of a training (or search) result: its starts ranked (``polish.rank_starts``),
        the first that polishes valid (with polish_routes N: the shortest valid of the first N),
        else the first start polished as given (not screened), else the shortest valid geometric
        start, tightened (``polish.tighten_route``), or a failed polish rescued past the table's
        bounds (`_rescued`), else its chosen route. Raises NoValidRouteFound when there is
        nothing to polish (None instead when not required: the engine search falls back to a
        fine-tune, the fine-tune to training the pipe alone)."""
        from slpr_planner.polish import polish_route, rank_starts

        if self.training_csv is not None:
            result.curve.to_csv(self.training_csv)
        if self.recording is not None:
            result.curve.log_to_rerun(self.recording, f"train/{task.id}")
        if cancel_checker():
            raise PlanningCancelled(f"routing of {task.id} cancelled")
        starts = self._starts(result)
        if not starts:
            if not required:
                return None
            raise NoValidRouteFound(
                f"no training episode and not the final policy reached the target within "
                f"{self.config.env.max_steps} steps ({result.episodes} episodes)")
        route = result.chosen
        if self.config.polish.enabled:
            best, first, failures = None, None, []
            ranked = rank_starts(environment, task, starts, self.config.polish, self.config.env)
            for tried, start in enumerate(ranked[:max(SHAPE_TRIES, self.polish_routes)], 1):
                outcome = polish_route(environment, task, start.free_points, start.free_weights,
                                       self.config.polish, self.config.env, raw_length_mm=start.raw_length_mm)
                polished = outcome.route
                first = first or polished
                if not polished.success:
                    failures.append(outcome)
                if polished.success and (best is None or polished.metrics.length < best.metrics.length):
                    best = polished
                if best is not None and tried >= self.polish_routes:
                    break  # the first valid polish; with polish_routes N, the shortest of the first N
            if best is None:
                # The screening descends every start before its polish, and that descent can break
                # a rule the start met: pipe-7 beside pipe-12 had three valid arrivals, each screened
                # into a bend 0.1-3.8 mm under the radius just past its start straight. The first
                # start as given, polished alone, falls back to itself.
                points, weights = starts[0]
                as_given = polish_route(environment, task, points, weights, self.config.polish, self.config.env)
                if as_given.route.success:
                    best = as_given.route
                else:
                    failures.append(as_given)
            if best is None or best.metrics.length > _port_distance(task) + ON_LINE_MM:
                for outcome in geometric.outcomes(best):
                    if not outcome.route.success:
                        failures.append(outcome)
                    elif best is None or outcome.route.metrics.length < best.metrics.length:
                        best = outcome.route
            best = self._rescued(environment, task, best, failures)
            route = best or route or first
        elif route is None and required:
            raise NoValidRouteFound(f"no clean training route of {task.id} passed the rules "
                                    f"(polishing is off)")
        return route

    def _rescued(self, environment, task, best: Route | None, failures: list) -> Route | None:
        """best tightened (``polish.tighten_route``), or a failed polish (``polish.PolishResult``) a
        few mm short of its rules that descends valid past the table's bounds
        (``polish.rescue_route``), tried nearest its rules first: with no valid route the first
        within RESCUE_LONGER of the shortest failure (then tightened), beside a valid one the
        first of those shorter than it that comes out shorter than it tightened. The table's bounds
        can leave a route beside a neighbour no room to bend open, and the shorter way a start
        took no room for its last fraction of a mm (pipe-13's line start polished to 1165.8 mm,
        0.38 mm under the bend radius, rescued to 1130.3 mm, where the valid grid start's came out
        1198.3 mm, 1169.4 mm tightened)."""
        from slpr_planner.polish import rescue_route, route_length, shortfall, tighten_route

        polish, env = self.config.polish, self.config.env
        failures = [f for f in failures if f.route.curve is not None]  # a shape check's failure counts too
        if best is not None:
            shorter = [f for f in failures if route_length(f.route) < best.metrics.length]
            best = tighten_route(environment, task, best, polish, env)
            for failed in sorted(shorter, key=lambda f: shortfall(f.route)):
                rescued = rescue_route(environment, task, failed, polish, env)
                if rescued is not None and rescued.metrics.length < best.metrics.length:
                    return rescued
            return best
        longest = RESCUE_LONGER * min((route_length(f.route) for f in failures), default=math.inf)
        for failed in sorted(failures, key=lambda f: shortfall(f.route)):
            rescued = rescue_route(environment, task, failed, polish, env)
            if rescued is not None and rescued.metrics.length <= longest:
                return tighten_route(environment, task, rescued, polish, env)
        return None

    def _geometric_starts(self, task, environment) -> GeometricStarts:
        """This plan's geometric starts (``GeometricStarts``): forked now with parallel_starts,
        when the polish will use them."""
        kinds = [kind for kind, on in (("grid", self.grid_start), ("line", self.line_start)) if on]
        polished = self.config.polish.enabled and bool(kinds)
        return GeometricStarts(task, environment, self.config, kinds, fork=self.parallel_starts and polished)

    def _straight(self, task, environment) -> Route:
        """The port stubs joined with no free control point (the `straight` method's tube), judged."""
        from slpr_planner.evaluation import judged_route
        from slpr_planner.ports import straight_tube

        return judged_route(environment, task, straight_tube(task, environment), self.name, free_control_points=0)

    @staticmethod
    def _starts(result) -> list[tuple]:
        """Free (points, weights) to rank and polish: the chosen route when it is valid, then the
        result's candidates (clean training routes; an engine search's arrivals: the clean ones
        first, then those that broke the table fewest times, which the shaping polish may take out
        of the obstacle's zone); without a valid chosen route, the candidates and the policy's."""
        chosen = result.chosen_free if result.chosen is not None and result.chosen.success else None
        others = [(c.free_points, c.free_weights) for c in result.candidates
                  if chosen is None or c.free_points is not chosen[0]]
        if chosen is not None:
            return [chosen, *others]
        return others + ([result.chosen_free] if result.chosen_free is not None else [])


class GeometricStarts:
    """The geometric starts of one plan, each polished on its own: the grid path's
    (``grid_path``) and the straight line's between the port stubs (``nurbs_fit.line_start``),
    the ways round the proposal's starts may all miss. With fork, they are polished in a forked
    child (``forked``) from the plan's start on, beside its search and on the same state: the
    second core (measured on the default engine's 22 new tasks, each alone, in one slow hour:
    median planning time 1.20 s and 1.21 s in turn, 0.93 s and 0.86 s forked; all 22 valid).
    Else, or when the child fails, they are polished here when a plan's polish asks, judging only
    shapes shorter than its best (``polish_route``'s shorter_than)."""

    def __init__(self, task, environment, config, kinds: list[str], fork: bool) -> None:
        from slpr_planner.forked import ForkedCall
        from slpr_planner.grid_path import grid_start
        from slpr_planner.nurbs_fit import line_start
        from slpr_planner.polish import polish_route

        self.task, self.environment, self.config = task, environment, config
        self.starts = [{"grid": grid_start, "line": line_start}[kind] for kind in kinds]
        self.polish = polish_route  # imported here: a forked child imports nothing
        self._forked = ForkedCall(self.polished, None) if fork else None
        self._outcomes: list | None = None  # the forked child's, once received

    def outcomes(self, best: Route | None) -> list:
        """Each start's polish (``polish.PolishResult``; with best, only shapes shorter than it
        judged: with a forked child, none is left out)."""
        if self._forked is not None:
            self._outcomes, self._forked = self._forked.result(), None
        return self._outcomes if self._outcomes is not None else self.polished(best)

    def polished(self, best: Route | None) -> list:
        """Each start polished (those shorter than best judged; best None: all)."""
        frees = [start(self.environment, self.task) for start in self.starts]
        return [self.polish(self.environment, self.task, free, None, self.config.polish, self.config.env,
                            shorter_than=None if best is None else best.metrics.length)
                for free in frees if free is not None]  # None: the grid has no path

    def __enter__(self) -> GeometricStarts:
        return self

    def __exit__(self, *exc_info) -> None:
        if self._forked is not None:
            self._forked.close()  # not asked for (a straight route, or cancelled): killed


register_planner("slpr", SlprPlanner)
