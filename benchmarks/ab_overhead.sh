#!/usr/bin/env bash
# The overhead bench of this tree against another commit's, alternating in one call, so that both read the same
# card at the same time (the machines are shared and drift between calls).
#
#   here:        bash benchmarks/ab_overhead.sh --make REF     # writes REF's tree to .ab/ (ignored), to carry
#   GPU machine: bash benchmarks/ab_overhead.sh [ROUNDS]       # carry [".ab"]; pbf-warp's dependencies importable
#
# Each round runs this tree, then .ab, with the README's command; OVERHEAD_SIZES (default 1M) and DEVICE (default
# cuda) choose the slab and device. Both trees run from source (PYTHONPATH first, so an installed pbf-warp is not
# used): run it from the repository root.
set -uo pipefail
if [ "${1:-}" = "--make" ]; then
    rm -rf .ab && mkdir .ab && git archive "${2:?a commit}" | tar -x -C .ab && git rev-parse "$2" > .ab/REF
    echo ".ab: $(cat .ab/REF)"
    exit 0
fi
[ -d .ab ] || { echo "ab_overhead.sh: no .ab/ here: make it with --make REF and carry it" >&2; exit 2; }
export PYTHONUNBUFFERED=1
base=${PYTHONPATH:-}
root=$(pwd)
for r in $(seq "${1:-3}"); do
    for t in "$root" "$root/.ab"; do
        name=$([ "$t" = "$root" ] && echo "this tree" || echo "$(cat .ab/REF 2>/dev/null || echo .ab)")
        echo "== round $r: $name"
        (cd "$t" && PYTHONPATH="$t${base:+:$base}" python3 -m pbf_warp.cli bench --device "${DEVICE:-cuda}" --overhead \
            --sizes "${OVERHEAD_SIZES:-1M}" --writers 8 --rounds 3 --frames 60 2>&1 | grep -v 'rms speed')
    done
done
