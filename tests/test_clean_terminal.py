"""A ``train_grpo`` run prints no traceback that is not an error (issue #34, "a clean terminal").

The run goes in a fresh interpreter, the way a user's script runs it, after a token fit
(sklearn, which imports joblib's loky: loky renames every multiprocessing semaphore
``/loky-<pid>-...``, and resource-tracker tracebacks about them were the noise), with
worker processes (``multisync`` and ``parallel``: spawned), once as it is and once with a
worker killed mid-run. Its stderr must hold no ``Traceback``, no ``KeyError`` and no
leaked-semaphore warning.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent('''
    import multiprocessing as mp
    import os
    import signal
    import sys
    import tempfile
    import threading
    import time
    from pathlib import Path

    from torchrl_extoken.envs import generate_demos
    from torchrl_extoken.modules import ExTokenActor
    from torchrl_extoken.tokens import fit_tokens
    from torchrl_extoken.training import GRPOConfig, train_grpo
    from torchrl_extoken.training.watchdog import WorkerDiedError


    def kill_a_worker_after_the_first_checkpoint(out):
        while not (Path(out) / "checkpoint.pt").exists():
            time.sleep(0.05)
        os.kill(max(p.pid for p in mp.active_children()), signal.SIGKILL)


    def main():
        fit_tokens(generate_demos("spatial", 4, tasks=[0], progress=False), K=2, seed=0)
        actor = ExTokenActor(num_tokens=3, chunk_size=8, d_model=8, num_layers=1, num_heads=1,
                             instruction="task_id", num_tasks=10, seed=0)
        kill = sys.argv[2] == "kill"
        out = tempfile.mkdtemp()
        config = GRPOConfig(tasks=[0, 1], steps=50 if kill else 2, rollouts_per_step=8,
                            group_size=4, collector=sys.argv[1], num_workers=2,
                            eval_init_states=1, eval_every=0 if kill else 1, progress=False,
                            epochs=1, minibatch_size=64, tokens="uniform", out=out)
        if kill:
            threading.Thread(target=kill_a_worker_after_the_first_checkpoint, args=(out,),
                             daemon=True).start()
        try:
            train_grpo(config, actor)
        except WorkerDiedError as err:  # what the user sees instead of a traceback
            print("worker died:", err)
        print("finished")


    if __name__ == "__main__":
        main()
''')


@pytest.mark.slow
@pytest.mark.parametrize("collector", ["multisync", "parallel"])
@pytest.mark.parametrize("fault", ["none", "kill"])
def test_train_grpo_with_workers_leaves_a_clean_terminal(tmp_path, collector, fault):
    """Also when a worker is killed mid-run: the watchdog's error, and no tracker noise
    about the semaphores the dead worker never released."""
    script = tmp_path / "run.py"
    script.write_text(SCRIPT)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(script), collector, fault], capture_output=True,
                          text=True, timeout=600, cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "finished" in proc.stdout
    assert ("worker died:" in proc.stdout) == (fault == "kill"), proc.stdout[-2000:]
    for noise in ("Traceback", "KeyError", "leaked semaphore", "resource_tracker"):
        assert noise not in proc.stderr, f"{noise!r} in stderr:\n{proc.stderr[-3000:]}"
