#!/usr/bin/env bash
# The controller comparison in one command: flies bench/campaigns/controllers/
# paper.toml, state-feedback.toml and integral.toml (the paper's grid, 3 repetitions,
# compensated planner) against the mock device into OUT/<kind>/, then scores them:
# side by side with `hopbench replay ... --compare` where this hopbench has it, else
# one report per controller.
#
# Usage: bench/scripts/controllers.sh [OUT]   (OUT defaults to campaign-runs/controllers)
# Builds hopbench in release first; extra campaign options go in HOPBENCH_CAMPAIGN_ARGS.
set -euo pipefail
cd "$(dirname "$0")/../.."
out=${1:-campaign-runs/controllers}

cargo build --release -p hopbench >&2
bin=${CARGO_TARGET_DIR:-target}/release/hopbench
mkdir -p "$out"
dirs=()
for kind in paper state-feedback integral; do
    dir="$out/$kind"
    # shellcheck disable=SC2086 # the extra options are split on purpose
    "$bin" campaign run "bench/campaigns/controllers/$kind.toml" --device mock \
        --out "$dir" ${HOPBENCH_CAMPAIGN_ARGS:-} >"$dir.log" 2>&1 || true
    dirs+=("$dir")
done
if "$bin" replay --help | grep -q -- '--compare'; then
    "$bin" replay "${dirs[@]}" --compare
else
    for dir in "${dirs[@]}"; do
        echo "== $dir"
        "$bin" replay "$dir" || true
    done
fi
