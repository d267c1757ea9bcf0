#!/usr/bin/env bash
# The suite runs on mujoco 3.3.0 (the default pin, what Meta-World / gymnasium-robotics /
# robosuite need) and on 4.0.x. This builds a second venv with mujoco 4.0.1 and the
# matching dm-control 1.0.52, then runs the env tests and the throughput benchmark there.
#
#   bash benchmarks/mujoco_compat.sh            # venv in .venv-mujoco4, results/env_throughput_mujoco4.json
#   bash benchmarks/mujoco_compat.sh --seconds 1 --out /tmp/t.json   # extra args go to the benchmark
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv-mujoco4}
python3 -m venv "$VENV"
"$VENV/bin/pip" install -q -e ".[dev]"
# Override the default physics pin. mujoco 4 splits into mujoco + mujoco-core: installing
# it over the monolithic 3.3.0 leaves broken bindings, so remove 3.3.0 first.
"$VENV/bin/pip" uninstall -q -y mujoco dm-control
"$VENV/bin/pip" install -q "mujoco==4.0.1" "dm-control==1.0.52"
"$VENV/bin/python" -c "import mujoco, dm_control; print('mujoco', mujoco.__version__)"
"$VENV/bin/python" -m pytest -q -p no:cacheprovider tests/test_envs.py tests/test_experts.py tests/test_demos.py
"$VENV/bin/python" benchmarks/env_throughput.py --out results/env_throughput_mujoco4.json "$@"
