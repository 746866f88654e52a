#!/usr/bin/env bash
# Builds the Fast DDS peer into target/fastdds_peer/ (types generated there by fastddsgen); a no-op when it is up
# to date. Needs libfastrtps-dev, fastddsgen, cmake and g++ (Debian 12: Fast DDS 2.9, fastddsgen 2.3).
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(cd "$HERE/../../.." && pwd)"
BUILD="$ROOT/target/fastdds_peer"
for tool in cmake g++ fastddsgen; do
  command -v "$tool" >/dev/null || { echo "fastdds peer: $tool not found (apt-get install -y libfastrtps-dev fastddsgen cmake g++)" >&2; exit 2; }
done
[ -f "$BUILD/CMakeCache.txt" ] || cmake -S "$HERE" -B "$BUILD" -DCMAKE_BUILD_TYPE=Release >/dev/null
# Low priority: the machine's cores are shared with whatever else runs.
if ! nice -n 10 cmake --build "$BUILD" -j "$(nproc)" >"$BUILD/build.log" 2>&1; then
  grep -v "^Loading templates\|^Adding project\|^Processing the file\|^Generating " "$BUILD/build.log" | tail -40 >&2
  echo "fastdds peer: build failed (full log: $BUILD/build.log)" >&2
  exit 1
fi
echo "$BUILD/fastdds_peer"
