#!/usr/bin/env bash
# Throughput of two revisions side by side on this machine, in one run.
#
#   scripts/bench_revisions.sh OLD_REV NEW_REV OUT_DIR [ROUNDS] [-- extra gmflow serve flags]
#
# Each revision is checked out in a temporary worktree and serves with its own code and its own
# shipped model folder (models/gmflow-small), with the same flags; the servers run one at a
# time, alternately, ROUNDS times (default 2), and this checkout's `gmflow bench service` drives
# each one on the same demo scenes (latency at concurrency 1, then the closed-loop sweep), so
# the load generator is the same for both.  Absolute figures drift with the machine within an
# hour; compare the rounds of one run.  Writes OUT_DIR/<rev>-round<k>.json and prints a table.
set -euo pipefail

old=${1:?OLD_REV} new=${2:?NEW_REV} out=${3:?OUT_DIR}
shift 3
rounds=2
if [[ $# -gt 0 && $1 != "--" ]]; then rounds=$1; shift; fi
[[ ${1:-} == "--" ]] && shift
serve_flags=("$@")

root=$(git rev-parse --show-toplevel)
python=${PYTHON:-$root/.venv/bin/python}
levels=${LEVELS:-1 2 4}
duration=${SWEEP_DURATION:-8}
work=$(mktemp -d)
cleanup() {
    for tree in "$work"/tree-*; do
        [[ -d $tree ]] && git -C "$root" worktree remove --force "$tree"
    done
    rm -rf "$work"
}
trap cleanup EXIT
mkdir -p "$out"
for rev in "$old" "$new"; do
    git -C "$root" worktree add --detach -q "$work/tree-$rev" "$rev"
done

serve() {  # rev -> starts its server in the background; sets pid and port
    local rev=$1 port_file="$work/port-$1"
    rm -f "$port_file"
    # run from the revision's tree: python -m puts that tree's service package first on the path
    (cd "$work/tree-$rev" && exec env PYOPENGL_PLATFORM=osmesa "$python" -m service.cli serve --host 127.0.0.1 \
        --port 0 --metrics-port 0 --health-port -1 --port-file "$port_file" --log-level WARNING \
        --model models/gmflow-small --objects objects/demo "${serve_flags[@]}") > "$work/server-$rev.log" 2>&1 &
    pid=$!
    for _ in $(seq 600); do
        [[ -s $port_file && $(tail -c1 "$port_file" | od -An -c) == *'\n'* ]] && break
        kill -0 "$pid" 2>/dev/null || { cat "$work/server-$rev.log" >&2; exit 1; }
        sleep 0.2
    done
    read -r port metrics_port _ < "$port_file"
}

for round in $(seq "$rounds"); do
    for rev in "$old" "$new"; do
        serve "$rev"
        echo "round $round: $rev (pid $pid, port $port)" >&2
        # shellcheck disable=SC2086
        "$python" -m service.cli bench service --target "127.0.0.1:$port" \
            --metrics-url "http://127.0.0.1:$metrics_port/metrics" --server-pid "$pid" --objects "$root/objects/demo" \
            --latency-iterations 4 --sweep-iterations 4 --concurrency-levels $levels --sweep-duration "$duration" \
            --json "$out/$rev-round$round.json" > "$out/$rev-round$round.txt"
        kill -TERM "$pid"
        wait "$pid" || true
    done
done

"$python" - "$out" "$old" "$new" "$rounds" <<'EOF'
import json, sys
from pathlib import Path
out, old, new, rounds = Path(sys.argv[1]), sys.argv[2], sys.argv[3], int(sys.argv[4])
print("| round | revision | latency p50 ms (c = 1) | saturation req/s | at concurrency | p99 ms there |")
print("|---|---|---|---|---|---|")
for k in range(1, rounds + 1):
    for rev in (old, new):
        r = json.loads((out / f"{rev}-round{k}.json").read_text())
        s = r["saturation"]
        p50 = next(row["latency_ms"]["p50"] for row in r["latency"] if row["iterations"] == 4)
        print(f"| {k} | {rev} | {p50:.1f} | {s['rps']:.1f} | {s['concurrency']} | {s['p99_ms']:.0f} |")
EOF
