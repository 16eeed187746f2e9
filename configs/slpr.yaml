# SLPR agent hyperparameters: the shipped defaults (identical to slpr_planner.rl.config's
# dataclass defaults; a test keeps them equal). Table 1 of the paper unless noted; every
# deviation is justified next to it. The paper's exact values: configs/slpr-paper.yaml.
episodes: 5000            # completed training episodes (Table 1)
candidates: 8             # shortest clean training routes kept for the exact check
patience: 1500            # beyond the paper: stop once a clean route exists and none shorter came
                          # for this many episodes (0: always all episodes)
env:
  max_steps: 30           # Table 1: 20. Measured trap: a 1.7 m route (about ten full steps) failed
                          # to arrive on 2 of 6 seeds with 20 steps (early policies almost never
                          # see the arrival reward); 30 fixed it on 8 of 8 at no cost on short tasks.
  max_step_mm: 100.0      # bound of each of dx, dy, dz (action * 100 mm), as in the prototype;
                          # null scales it with the layout space: (rho_max - rho_min) / 4
  weight_range: [0.5, 2.0]  # w of a new control point; action 0 -> 1.0 (log-uniform map)
  arrival_mm: 100.0       # d_max (Table 1)
  sample_mm: 5.0          # Delta l (Table 1)
  dense_samples: 64       # parameter samples per segment for the arc-length estimate
  bend_margin: 1.25       # beyond the paper: steps turned so each polygon joint bends at >= 1.25 x
                          # the bend-radius rule (0: the paper's free steps)
  closable_arrival: false # beyond the paper, on for an engine policy (slpr pretrain): arrive only
                          # where the closing bend into the end stub meets the bend rule
  arrival_lead_mm: 0.0    # beyond the paper (engine policy: 100): arrive at a lead-in point this
                          # far before the end stub, lined up with it
  cylindrical_frame: false  # beyond the paper (engine policy: true): state and step in the
                          # annulus' radial / tangential / axial frame
reward:                   # mu_1..mu_6 of Eq. 22 (mu_6: bend, beyond the paper)
  progress: 0.01          # Table 1
  length: 0.002           # Table 1
  violation: 0.5          # Table 1: 0.05. Measured trap: PPO converged to a route straight through
                          # the obstacle in 6 of 6 runs, because +10 on arrival dwarfs the ~-1.5 of
                          # crossing it; 0.5-1.0 gave clean routes.
  potential: 1.0          # Table 1
  arrival: 10.0           # Table 1
  bend: 0.05              # beyond the paper: R6, minus the bend excess past the bend-radius rule
                          # (mm of arc x excess ratio), so the policy learns bendable routes
ppo:
  num_envs: 32            # parallel episodes (paper: not given; 16-64 all learn, 32 is fastest here)
  rollout_steps: 16       # steps per episode slot per update: 512 samples per update
  gamma: 0.9              # Table 1
  gae_lambda: 0.98        # Table 1
  clip: 0.2               # Table 1
  actor_lr: 1.0e-4        # Table 1
  critic_lr: 5.0e-4       # Table 1
  update_epochs: 4
  minibatches: 2          # minibatches of 256
  hidden_layers: 2        # Table 1
  hidden_size: 256        # Table 1
  init_log_std: -0.5      # initial action std 0.61 (actions are clipped to [-1, 1])
  min_log_std: null       # floor of the log std (engine policy: -1.2, std 0.3: its search keeps
                          # sampling detours)
  entropy_coef: 0.0
  max_grad_norm: 0.5
  normalize_advantages: true
  anneal_lr: false
  torch_threads: 1        # on 2 cores one thread per training run is as fast as two
polish:                   # beyond the paper: shorten the chosen route, exact check as final gate
  enabled: true
  budget_ms: 80.0         # work of the search (shortening, then dropping points), in ms of the
                          # reference 2-core machine, counted, not timed: a seed gives the same
                          # route on every run (polish._Clock); the exact
                          # check of the result comes on top (benchmarks/bench_polish.py); 300 before
                          # the screening below, which gives the start it picks a head start, 250
                          # before the one-lookup table test and slpr's second start, the grid
                          # path's, 150 before tighten_ms, 120 before slpr's third start, the
                          # straight line's (every method's polish has this budget:
                          # rl.config.PolishConfig)
  max_evaluations: 3000   # route shapes the shortening may evaluate (batched)
  violation_penalty_mm: 1000.0
  bend_penalty: 200.0     # mm of length per mm of bend excess: the bend-radius rule as a penalty (gate: validity)
  bend_margin: 1.05       # the penalty aims 5% above the rule (its samples see a peak less sharply)
  drop_points: true       # then drop free control points while the route stays within
                          # drop_tolerance of its length, no worse on the table or the bend rule:
                          # fewer bends to make (manufacturability)
  drop_tolerance: 0.02    # relative length increase allowed per dropped point
  drop_tries: 3           # removals tried per round, cheapest first
  drop_evaluations: 1500  # route shapes per tried removal that is not short enough as is
  screen_ms: 60.0         # (counted as budget_ms) several starts (an engine search's arrivals): successive halving on the
                          # polish objective picks the one polished first (polish.rank_starts)
  shortcuts: 8            # runs of control points a start may have cut out first (a route that
                          # overshoots and loops back), the best by the objective if it breaks no more
  tighten_ms: 60.0        # (counted as budget_ms) then slpr's chosen route is shortened against the table's estimated zones,
                          # not its bounds, and judged again (polish.tighten_route): from 19-31 mm of
                          # wall clearance to 7-12 mm where the obstacles' gap is 5 mm
