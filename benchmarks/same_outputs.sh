#!/bin/bash
# Shows that a change leaves the numbers alone: runs a tiny flagship and a fixed-seed token
# fit and evaluation in two source trees (e.g. a worktree of the old commit and this one)
# and prints every summary.json field that differs, timings and paths left out.
#   git worktree add --detach /tmp/before <old-commit>
#   benchmarks/same_outputs.sh /tmp/before . /tmp/same_outputs
set -euo pipefail
BEFORE=$(realpath "$1"); AFTER=$(realpath "$2"); OUT=$(realpath -m "$3")
# the venv's python by its own path: resolving the link would leave the venv
PY=${PYTHON:-$(cd "$(dirname "$0")/.." && pwd)/.venv/bin/python}
for side in before after; do
  tree=$([ $side = before ] && echo "$BEFORE" || echo "$AFTER"); mkdir -p "$OUT/$side"
  (cd "$tree" && PYTHONPATH="$tree" "$PY" examples/libero_like_grpo.py --demos-per-task 6 \
     --warmup-steps 60 --eval-init-states 2 --rl-steps 2 --budget 16 \
     --selector-warmup-steps 20 --out "$OUT/$side/run" --no-progress > "$OUT/$side/stdout.txt" 2>&1)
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
done
diff "$OUT/before/eval.txt" "$OUT/after/eval.txt" && echo "token fit and evaluation: identical"
"$PY" - "$OUT" <<'PY'
import json, sys
out = sys.argv[1]
a, b = (json.load(open(f"{out}/{s}/run/summary.json")) for s in ("before", "after"))
SKIP = ("time", "wall", "seconds", "out")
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
walk(a, b)
print("flagship summary.json compared (timings and paths left out)")
PY
