# Parameters of `planner` (ros2 run slpr_planner planner --ros-args --params-file configs/ros/planner.yaml).
planner:
  ros__parameters:
    scene: configs/scenes/engine-default.yaml   # the same scene file as env_server's (task list, rules)
    method: slpr            # default method for goals that name none
    fallback_method: ""     # tried when a task's own method finds no valid route (e.g. ompl-bitstar)
    model_dir: results/models   # each task's model and route; empty = not saved
    rrd: results/planner.rrd
    route_on_start: true    # route every task (or `tasks`) once the first environment state arrives
    tasks: [""]             # subset of task ids; [""] = all
    register_pipes: true    # route the tasks as one layout, each routed pipe registered with env_server
    order: [""]             # tasks routed first, in this order; the rest larger diameter, then longer, first
    episodes: 0             # training episodes for a new route; 0 = configs/slpr.yaml's
    finetune_episodes: 100  # after a change (Section 5.4)
    goal_budget_s: 0.0      # wall-clock limit of one RoutePipe goal's plan (then TIMED_OUT); 0 = none
    move_pipes_for_goals: true  # a goal blocked by this planner's pipes moves them (with an engine model at once
                                # when they grow <= 15%, else when nothing else routes it)
    # With slpr.engine_model (below): after a change of the engine's obstacles, fine-tune the engine
    # policy for this many seconds in a background process (a float: 60.0, not 60) while routes go on
    # with the current model; the result goes to <engine_model>.tuned/v<version>-<digest>/ (the
    # model given is never written) and is used from the next plan on. 0.0 = off.
    engine_finetune_s: 60.0
    seed: 0
    frame_id: engine
    # Settings of one method as <method>.<option> ('-' in a method's name becomes '_'), checked at
    # start against the method's options; the service's own (seed, episodes, model) are added to them.
    # bsrrt:
    #   budget_s: 15.0
    # ompl_rrtstar:
    #   budget_s: 10.0
    # slpr:
    #   config: configs/slpr-paper.yaml
    #   engine_model: results/engine   # a directory written by `slpr pretrain --out DIR`
