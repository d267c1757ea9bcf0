import os

os.environ.setdefault("RL_WARNINGS", "0")

import pytest  # noqa: E402
import torch  # noqa: E402

# Two intra-op threads on two shared cores make the small models here ~10x slower.
torch.set_num_threads(1)


def pytest_collection_modifyitems(config, items):
    """Skips ``@pytest.mark.rendering`` tests, with the renderer's own error as the reason,
    where no offscreen GL backend works; the state-only tests run everywhere."""
    rendering = [item for item in items if item.get_closest_marker("rendering")]
    if not rendering:
        return
    from torchrl_extoken.envs.rendering import rendering_unavailable_reason

    reason = rendering_unavailable_reason()
    if reason is not None:
        for item in rendering:
            item.add_marker(pytest.mark.skip(reason=reason))


@pytest.fixture
def load_benchmark():
    """Imports ``benchmarks/<name>.py`` as a module (the folder is not a package)."""
    import importlib.util
    import sys
    from pathlib import Path

    def load(name: str):
        path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
        return module

    return load
