#!/usr/bin/env bash
# Every fuzz target for MINUTES of wall time each (issue 24; docs/testing.md "Fuzzing"). Not a
# CI test: CI runs the same targets for a fixed, small number of cases.
#
#   scripts/fuzz.sh MINUTES        # e.g. 10
#
# The parsers of cobev-data (fuzz_parsers::) run beside the configs, checkpoints, bundles and
# torch files of cobev-pipeline (fuzz_configs::, fuzz_torch_files::), one target at a time in
# each, so each target has about one core. Any input that panics is written to
# target/tmp/fuzz-crashes/ and fails its target. The logs and a table of targets, seconds and
# cases go to $OUT (default runs/fuzz).
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
minutes="${1:?usage: scripts/fuzz.sh MINUTES}"
export FUZZ_SECONDS
FUZZ_SECONDS=$(python3 -c "import sys; print(max(1, round(float(sys.argv[1]) * 60)))" "$minutes")
OUT="${OUT:-runs/fuzz}"
mkdir -p "$OUT"
# Build first, so that the two runs below do not wait on each other's compilation. (--workspace
# with --test, not -p: the workspace's feature set, so nothing is rebuilt.)
cargo test --workspace --test data --test pipeline --no-run
set +e
cargo test --workspace --test data fuzz_parsers:: -- --nocapture --test-threads=1 \
    > "$OUT/data.log" 2>&1 &
data=$!
cargo test --workspace --test pipeline fuzz_ -- --nocapture --test-threads=1 \
    > "$OUT/pipeline.log" 2>&1
pipeline=$?
wait "$data"
data=$?
set -e
{
    echo "| target | seconds | cases | panics |"
    echo "|---|---:|---:|---:|"
    grep -ohE 'fuzz [a-z0-9_]+: [0-9]+ cases in [0-9.]+ s, [0-9]+ panics' \
        "$OUT/data.log" "$OUT/pipeline.log" |
        sed -E 's/^fuzz ([^:]+): ([0-9]+) cases in ([0-9.]+) s, ([0-9]+) panics/| \1 | \3 | \2 | \4 |/'
} | tee "$OUT/summary.md"
grep -h '^test result' "$OUT/data.log" "$OUT/pipeline.log"
if [ "$data" -ne 0 ] || [ "$pipeline" -ne 0 ]; then
    echo "a fuzz target failed: see $OUT/*.log and target/tmp/fuzz-crashes/" >&2
    exit 1
fi
