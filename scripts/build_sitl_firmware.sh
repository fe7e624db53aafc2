#!/usr/bin/env bash
# Fetches and builds the Crazyflie firmware for software in the loop (CrazySim's fork,
# llanesc/crazyflie-firmware, branch sitl-release; its cmake target cf2), for
# `drake-mfc emulate --firmware PATH/cf2`. Nothing of it is committed: it goes to
# ${SITL_DIR:-$HOME/.cache/drake-mfc/sitl} (the binary: $SITL_DIR/build/cf2).
# Usage: bash scripts/build_sitl_firmware.sh
#   FIRMWARE_URL, FREERTOS_URL, SIMULATION_URL: other clones (a mirror) of the three repositories
#   FIRMWARE_REF: the commit or branch (default: 6a4d2d00, sitl-release, known to build in ~40 s on 2 cores)
set -euo pipefail
SITL_DIR=${SITL_DIR:-$HOME/.cache/drake-mfc/sitl}
FIRMWARE_URL=${FIRMWARE_URL:-https://github.com/llanesc/crazyflie-firmware.git}
FREERTOS_URL=${FREERTOS_URL:-https://github.com/FreeRTOS/FreeRTOS-Kernel.git}
SIMULATION_URL=${SIMULATION_URL:-https://github.com/llanesc/crazyflie-simulation.git}
FIRMWARE_REF=${FIRMWARE_REF:-6a4d2d00}
command -v cmake >/dev/null && command -v gcc >/dev/null || { echo "needs cmake and gcc (apt-get install -y cmake build-essential)" >&2; exit 2; }
src="$SITL_DIR/src"
if [ ! -d "$src/.git" ]; then
    echo "sitl: cloning $FIRMWARE_URL" >&2
    git clone -q "$FIRMWARE_URL" "$src"
fi
git -C "$src" checkout -q "$FIRMWARE_REF"
# the two submodules cmake needs: the FreeRTOS kernel and the simulation folder, at the commits the firmware pins
for sub in "vendor/FreeRTOS $FREERTOS_URL" "tools/crazyflie-simulation $SIMULATION_URL"; do
    set -- $sub
    pin=$(git -C "$src" ls-tree HEAD "$1" | awk '{print $3}')
    if [ ! -e "$src/$1/.git" ] || [ "$(git -C "$src/$1" rev-parse HEAD 2>/dev/null)" != "$pin" ]; then
        echo "sitl: $1 at $pin from $2" >&2
        rm -rf "${src:?}/$1"
        git clone -q "$2" "$src/$1"
        git -C "$src/$1" checkout -q "$pin"
    fi
done
# the socket link's receive queue drops a packet when full (xQueueSend with no wait): cflib's UDP driver never
# resends, so a lost packet can hang a connect; make the hand-off wait instead (one line)
sed -i 's/xQueueSend(crtpPacketDelivery, &p, 0);/xQueueSend(crtpPacketDelivery, \&p, portMAX_DELAY);/' \
    "$src/src/hal/src/socketlink.c"
mkdir -p "$SITL_DIR/build"
log="$SITL_DIR/build.log"
echo "sitl: building cf2 (about 40 s on 2 cores; the compiler's output in $log)" >&2
if ! { cmake -S "$src/sitl_make" -B "$SITL_DIR/build" -DCMAKE_BUILD_TYPE=Release \
       && cmake --build "$SITL_DIR/build" --target cf2 -j "$(nproc)"; } >"$log" 2>&1; then
    tail -20 "$log" >&2
    echo "sitl: the build failed; the whole log: $log" >&2
    exit 1
fi
echo "$SITL_DIR/build/cf2"
