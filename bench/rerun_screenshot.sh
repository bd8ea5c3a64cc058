#!/usr/bin/env bash
# A screenshot of a Rerun recording exactly as the viewer shows it, headless.
#
#   bench/rerun_screenshot.sh RUN/replay.rrd [OUT.png] [WIDTHxHEIGHT]
#
# Runs the real viewer of this venv under Xvfb with Mesa's software Vulkan (llvmpipe);
# on Debian/Ubuntu: apt-get install xvfb mesa-vulkan-drivers libgl1-mesa-dri libegl1 libvulkan1
# (and xdotool, to keep the pointer out of the picture).
# It takes about half a minute on a CPU. The PNG is at twice the window size (the viewer
# renders at 2 pixels per point). The default blueprint stored in the recording sets
# the layout; this script changes nothing in it. Regenerates the README's picture.
set -euo pipefail

if [[ $# -lt 1 || $1 == -h || $1 == --help ]]; then
    sed -n '2,10s/^# \{0,1\}//p' "$0"
    exit 2
fi
rrd=$1
out=${2:-${rrd%.rrd}.png}
size=${3:-1280x720}
w=${size%x*}
h=${size#*x}
here=$(cd "$(dirname "$0")" && pwd)
rerun=${RERUN:-$here/../.venv/bin/rerun}

[[ -f $rrd ]] || { echo "$rrd: no such recording" >&2; exit 2; }
[[ -x $rerun ]] || rerun=$(command -v rerun) || { echo "no rerun viewer (set RERUN=...)" >&2; exit 2; }
command -v xvfb-run >/dev/null || { echo "needs xvfb-run (apt-get install xvfb ...)" >&2; exit 2; }

# Xvfb's pointer starts at the screen's centre, where the viewer opens its window: move
# it to a corner first (xdotool, if installed) so that no hover tooltip is photographed.
# --new: never hand the file to a viewer that is already running.
XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-$(mktemp -d)} \
    xvfb-run -a -s "-screen 0 $((w + 64))x$((h + 64))x24" sh -c '
        command -v xdotool >/dev/null && xdotool mousemove 0 0
        exec "$@"' sh \
    "$rerun" --new "$rrd" --screenshot-to "$out" --window-size "$size" >/dev/null 2>&1
[[ -s $out ]] || { echo "no screenshot written to $out" >&2; exit 1; }
echo "$out"
