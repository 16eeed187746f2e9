# Parameters of `env_server` (ros2 run slpr_env_server env_server --ros-args --params-file configs/ros/env_server.yaml).
# Paths are relative to the working directory the node is started from.
env_server:
  ros__parameters:
    scene: configs/scenes/engine-default.yaml   # scene YAML (mm)
    frame_id: engine
    cell_size: 0.0        # mm; 0 = the pipe diameter (the paper's choice)
    rrd: ""               # Rerun recording; empty = none
    coalesce_s: 0.02      # updates arriving within this period are applied and published as one batch
    planner_timeout_s: 5.0  # a planner gone from the graph this long loses its layout-queue tasks to the others
    scenario: ""          # set (here or at run time) to a scenario id of the scene to apply it
    reserve_port_straights: true  # every task's port straights kept clear of the other pipes from the start
    state_dir: results/env_server   # journal of every accepted change, replayed on restart (same obstacles,
                                    # same version); "" = next to rrd (<rrd>.state/), or none without rrd
