#!/bin/bash
# Reruns tests/test_grpo_learning.py once per seed given (EXTOKEN_LEARNING_SEED), as if on
# that many machines, and prints each run's measured lines and its pytest verdict.
#   benchmarks/learning_test_seeds.sh 0 1 2 3 4 5 6 7 8 9 | tee results/learning_test_seeds.log
# On two cores, run two lists side by side (e.g. "5 0 1 2 3" and "6 7 8 9 4").
cd "$(dirname "$0")/.."
for s in "$@"; do
  echo "=== seed $s $(date +%T)"
  EXTOKEN_LEARNING_SEED=$s .venv/bin/python -m pytest -q -p no:xdist -p no:cacheprovider -s \
    tests/test_grpo_learning.py 2>&1 | grep -E "learning seed|passed|failed|Error|assert|FAILED"
  echo "=== seed $s done $(date +%T)"
done
