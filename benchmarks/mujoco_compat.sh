#!/usr/bin/env bash
# The suite runs on mujoco 3.3.0 (the default pin, what Meta-World / gymnasium-robotics /
# robosuite need) and on 4.x. This builds a second venv with the newest mujoco 4 and its
# matching dm-control (4.1.0 + 1.0.53 by default; dm-control 1.0.53 needs mujoco>=4.1.0),
# then runs the env tests and the throughput benchmark there.
#
#   bash benchmarks/mujoco_compat.sh            # venv in .venv-mujoco4, results/env_throughput_mujoco4.json
#   bash benchmarks/mujoco_compat.sh --seconds 1 --out /tmp/t.json   # extra args go to the benchmark
#   MUJOCO_VERSION=4.0.1 DM_CONTROL_VERSION=1.0.52 bash benchmarks/mujoco_compat.sh  # another pair
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv-mujoco4}
MUJOCO_VERSION=${MUJOCO_VERSION:-4.1.0}
DM_CONTROL_VERSION=${DM_CONTROL_VERSION:-1.0.53}
python3 -m venv "$VENV"
"$VENV/bin/pip" install -q -e ".[dev]"
# Override the default physics pin. mujoco 4 splits into mujoco + mujoco-core: installing
# it over the monolithic 3.3.0 leaves broken bindings, so remove 3.3.0 first.
"$VENV/bin/pip" uninstall -q -y mujoco dm-control
if ! "$VENV/bin/pip" install -q "mujoco==$MUJOCO_VERSION" "dm-control==$DM_CONTROL_VERSION"; then
  echo "mujoco==$MUJOCO_VERSION + dm-control==$DM_CONTROL_VERSION did not install from this" \
       "package index (mujoco $MUJOCO_VERSION needs mujoco-core==$MUJOCO_VERSION);" \
       "set MUJOCO_VERSION and DM_CONTROL_VERSION to check another pair." >&2
  exit 1
fi
"$VENV/bin/python" -c "import mujoco, dm_control; print('mujoco', mujoco.__version__)"
"$VENV/bin/python" -m pytest -q -p no:cacheprovider tests/test_envs.py tests/test_experts.py tests/test_demos.py
"$VENV/bin/python" benchmarks/env_throughput.py --out results/env_throughput_mujoco4.json "$@"
