#!/usr/bin/env bash
# Screenshot of a Rerun recording as it opens (its default blueprint), with the real viewer:
#   scripts/screenshot_recording.sh [FILE.rrd] [OUT.png] [WIDTHxHEIGHT]
# defaults: results/demo/planner.rrd (written by `make demo`), docs/recording.png, 1280x800 points.
# Runs the viewer under a virtual X server with Mesa's software Vulkan (the GL renderer does not
# work there), the pointer parked in a corner (in the middle it would open a hover tooltip);
# needs, once: apt-get install xvfb xauth xdotool mesa-vulkan-drivers
set -euo pipefail
cd "$(dirname "$0")/.."
rrd=${1:-results/demo/planner.rrd}
out=${2:-docs/recording.png}
size=${3:-1280x800}
[ -f "$rrd" ] || { echo "no recording at $rrd (make demo writes results/demo/planner.rrd)" >&2; exit 1; }
for tool in xvfb-run xdotool; do
  command -v $tool >/dev/null || { echo "needs $tool: apt-get install xvfb xauth xdotool mesa-vulkan-drivers" >&2; exit 1; }
done
mkdir -p "$(dirname "$out")"
log=$(mktemp)
if ! timeout 300 xvfb-run -a -s "-screen 0 ${size%x*}x${size#*x}x24" bash -c \
    'xdotool mousemove 0 0 && RUST_LOG=error exec .venv/bin/rerun --renderer vulkan --window-size "$0" --screenshot-to "$1" "$2"' \
    "$size" "$out" "$rrd" >"$log" 2>&1; then
  tail -20 "$log" >&2; exit 1
fi
rm -f "$log"
echo "wrote $out from $rrd"
