#!/usr/bin/env bash
# The colcon path of README.md, as a check (CI runs it after the venv set-up): `colcon build` in
# ros_ws/ with colcon from PyPI against the venv's ROS 2 wheels, `source install/setup.bash`, then
# both nodes started from install/ the way `ros2 run` finds them (the ament index's package prefix,
# lib/<package>/<executable>), until the planner has received env_server's environment state.
# Leaves ros_ws/build, install and log in place (gitignored; a rerun builds incrementally).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
SCENE=$ROOT/configs/scenes/test-small.yaml
say() { printf '\033[1m[colcon]\033[0m %s\n' "$*"; }
# The venv is the underlay, as /opt/ros/jazzy is for a Debian install (what its setup.bash would export).
export PATH=$ROOT/.venv/bin:$PATH AMENT_PREFIX_PATH=$ROOT/.venv CMAKE_PREFIX_PATH=$ROOT/.venv

cd ros_ws
say "colcon build in ros_ws/"
start=$SECONDS
colcon build --event-handlers console_direct- >/dev/null 2>build.err || { cat build.err; tail -60 log/latest_build/*/stdout_stderr.log; exit 1; }
rm -f build.err
say "built in $((SECONDS - start)) s"
set +u  # the generated setup scripts read unset variables
# shellcheck disable=SC1091
source install/setup.bash
set -u

# Where `ros2 run <package> <executable>` looks: <prefix of the package in the ament index>/lib/<package>/.
executable() {
  python - "$1" "$2" <<'EOF'
import sys
from pathlib import Path
from ament_index_python.packages import get_package_prefix

package, name = sys.argv[1:]
path = Path(get_package_prefix(package)) / "lib" / package / name
if not path.is_relative_to(Path.cwd() / "install"):
    sys.exit(f"{package} resolves to {path}, not to ros_ws/install: the workspace overlay is not active")
print(path)
EOF
}
env_server=$(executable slpr_env_server env_server)
planner=$(executable slpr_planner planner)
python -c 'import slpr_msgs.msg, slpr_planner, sys; from pathlib import Path
for module in (slpr_msgs.msg, slpr_planner):
    assert "/ros_ws/install/" in module.__file__, f"{module.__name__} imported from {module.__file__}"'

# An isolated, localhost-only DDS domain, as the node tests use.
export ROS_DOMAIN_ID=$((100 + RANDOM % 100)) ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
logs=$(mktemp -d)
pids=()
stop() { for pid in "${pids[@]}"; do kill "$pid" 2>/dev/null || true; done; wait 2>/dev/null || true; }
trap stop EXIT
"$env_server" --ros-args -p scene:="$SCENE" >"$logs/env_server.log" 2>&1 & pids+=($!)
"$planner" --ros-args -p scene:="$SCENE" -p route_on_start:=false -p "model_dir:=''" -p "rrd:=''" \
  >"$logs/planner.log" 2>&1 & pids+=($!)
say "started $env_server and $planner (domain $ROS_DOMAIN_ID)"
for _ in $(seq 120); do
  if grep -q "environment version 0" "$logs/planner.log"; then
    say "the installed planner received the installed env_server's environment state"
    exit 0
  fi
  for pid in "${pids[@]}"; do kill -0 "$pid" 2>/dev/null || break 2; done
  sleep 0.5
done
say "the installed nodes did not exchange an environment state within 60 s; their logs:"
tail -n 30 "$logs"/*.log
exit 1
