#!/bin/bash
# Shows that a change leaves the numbers alone. Runs, in each of two source trees (e.g. a
# worktree of the old commit and this one):
#   - a tiny flagship (demos, tokens, warm-up, GRPO in its modes, greedy eval);
#   - a tiny RECAP example (value fit, advantage labels, SFT iterations);
#   - a fixed-seed token fit and evaluation;
#   - make_results.py over the committed cells (RESULTS.md and its plots);
# and prints every summary.json field that differs (timings and paths left out), and any
# difference in the eval lines or the generated report.
#   git worktree add --detach /tmp/before <old-commit>
#   benchmarks/same_outputs.sh /tmp/before . /tmp/same_outputs
# SIDES=after reruns only the second tree against a "before" folder kept from earlier.
set -euo pipefail
BEFORE=$(realpath "$1"); AFTER=$(realpath "$2"); OUT=$(realpath -m "$3")
SIDES=${SIDES:-"before after"}
# the venv's python by its own path: resolving the link would leave the venv
PY=${PYTHON:-$(cd "$(dirname "$0")/.." && pwd)/.venv/bin/python}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
for side in $SIDES; do
  tree=$([ $side = before ] && echo "$BEFORE" || echo "$AFTER"); rm -rf "$OUT/$side"; mkdir -p "$OUT/$side"
  (cd "$tree" && PYTHONPATH="$tree" "$PY" examples/libero_like_grpo.py --demos-per-task 6 \
     --warmup-steps 60 --eval-init-states 2 --rl-steps 2 --budget 16 \
     --selector-warmup-steps 20 --out "$OUT/$side/run" --no-progress > "$OUT/$side/stdout.txt" 2>&1)
  (cd "$tree" && PYTHONPATH="$tree" "$PY" examples/recap_extoken.py --tasks 0 --demos-per-task 4 \
     --warmup-steps 40 --iterations 2 --budget 16 --sft-steps 8 --eval-init-states 2 \
     --start "$OUT/$side/recap_start" --out "$OUT/$side/recap" --no-progress \
     > "$OUT/$side/recap_stdout.txt" 2>&1)
  (cd "$tree" && PYTHONPATH="$tree" "$PY" - > "$OUT/$side/eval.txt" <<'PY'
from torchrl_extoken.envs import generate_demos
from torchrl_extoken.evaluation import evaluate
from torchrl_extoken.modules import ExTokenActor
from torchrl_extoken.tokens import fit_tokens
book = fit_tokens(generate_demos("object", 6, seed=3, progress=False), K=3, seed=0)
print([book.task_centroids(t).sum().item() for t in book.tasks])
actor = ExTokenActor(instruction="task_id", num_tasks=10, num_tokens=3, seed=0)
for tokens in ("uniform", 1):
    r = evaluate(actor, "spatial", tokens=tokens, n_init_states=2, deterministic=False, seed=5,
                 progress=False)
    print(tokens, r.mean, r.success.tolist())
PY
)
  # the report over the committed cells, written outside the tree
  rm -rf "$OUT/$side/report"; mkdir -p "$OUT/$side/report"
  (cd "$tree" && PYTHONPATH="$tree" "$PY" benchmarks/make_results.py --out "$OUT/$side/report/RESULTS.md" \
     > "$OUT/$side/report_stdout.txt" 2>&1) || echo "make_results failed in $side: see $OUT/$side/report_stdout.txt"
done
diff "$OUT/before/eval.txt" "$OUT/after/eval.txt" && echo "token fit and evaluation: identical"
diff -r "$OUT/before/report" "$OUT/after/report" && echo "make_results report: identical"
"$PY" - "$OUT" <<'PY'
import json, sys
out = sys.argv[1]
SKIP = ("time", "wall", "seconds", "out", "fingerprint", "command", "start")
def walk(x, y, path=""):
    if isinstance(x, dict) and isinstance(y, dict):
        for k in sorted(set(x) | set(y)):
            if any(s in k for s in SKIP):
                continue
            if k not in x or k not in y:
                print(f"{path}/{k}: only {'after' if k in y else 'before'}")
            else:
                walk(x[k], y[k], f"{path}/{k}")
    elif isinstance(x, list) and isinstance(y, list) and len(x) == len(y):
        for i, (u, v) in enumerate(zip(x, y)):
            walk(u, v, f"{path}[{i}]")
    elif x != y:
        print(f"{path}: {x!r} -> {y!r}")
for name in ("run", "recap"):
    a, b = (json.load(open(f"{out}/{s}/{name}/summary.json")) for s in ("before", "after"))
    walk(a, b, name)
    print(f"{name} summary.json compared (timings, paths and fingerprints left out)")
PY
