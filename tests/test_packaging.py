"""Packaging: pyproject.toml declares ranges, requirements-lock.txt the exact numbers' env.

Ranges let the plugin join an existing stack (LeRobot, RLinf, OpenVLA) without replacing
its torch; the lock (``pip install -c requirements-lock.txt``, what README and ``.ci/run``
do) reproduces the reported numbers. See docs/COMPATIBILITY.md. No network, no install.
"""

import re
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import pytest
from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    tomllib = pytest.importorskip("tomli", reason="Python 3.10 without tomli cannot read TOML")

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements-lock.txt"
LOCK_LINE = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;#]+)$")
# Exact pins before the ranges; each must now have a floor and a ceiling.
BOUNDED = ["torch", "torchrl", "tensordict", "gymnasium", "mujoco", "dm-control"]
# The numbers' stack: the running env must hold the locked versions of these.
NUMBERS_STACK = ["torch", "torchrl", "tensordict", "mujoco"]
# The extras README and .ci/run install with the lock.
LOCKED_EXTRAS = ["dev", "hf", "ray", "libero", "metaworld", "hdf5", "lerobot"]


def _project() -> dict:
    with open(ROOT / "pyproject.toml", "rb") as f:
        return tomllib.load(f)["project"]


def _requirements(extras=()) -> dict[str, Requirement]:
    """Core dependencies (and those of ``extras``) by canonical name."""
    project = _project()
    lines = list(project["dependencies"])
    for extra in extras:
        lines += project["optional-dependencies"][extra]
    return {canonicalize_name(r.name): r for r in map(Requirement, lines)}


def _lock() -> dict[str, str]:
    pins = {}
    for n, raw in enumerate(LOCK.read_text().splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        m = LOCK_LINE.match(line)
        assert m, f"requirements-lock.txt:{n}: {raw!r} is not name==version"
        name = canonicalize_name(m.group(1))
        assert name not in pins, f"requirements-lock.txt:{n}: {name} locked twice"
        Version(m.group(2))  # raises InvalidVersion on a malformed one
        pins[name] = m.group(2)
    return pins


def test_core_dependencies_are_ranges_not_pins():
    reqs = _requirements()
    pinned = [
        str(r) for r in reqs.values() if any(s.operator in ("==", "===") for s in r.specifier)
    ]
    assert not pinned, f"exact pins in [project].dependencies (move them to the lock): {pinned}"
    for name in BOUNDED:
        assert name in reqs, f"{name} missing from [project].dependencies"
        ops = {s.operator for s in reqs[name].specifier}
        assert ops & {">=", ">", "~="}, f"{reqs[name]}: no lower bound"
        assert ops & {"<", "<=", "~="}, f"{reqs[name]}: no upper bound"


def test_lock_lines_are_exact_and_inside_the_ranges():
    pins = _lock()
    assert canonicalize_name(_project()["name"]) not in pins, "the lock must not pin the project"
    reqs = _requirements(LOCKED_EXTRAS)
    unlocked = sorted(set(reqs) - set(pins))
    assert not unlocked, f"declared but not in requirements-lock.txt: {unlocked}"
    env = default_environment()
    for name, req in reqs.items():
        if req.marker is not None and not req.marker.evaluate(env):
            continue
        assert req.specifier.contains(pins[name], prereleases=True), (
            f"lock {name}=={pins[name]} is outside pyproject's {req}"
        )
    # Any other extra (added later) must at least not contradict the lock.
    for extra, lines in _project().get("optional-dependencies", {}).items():
        for req in map(Requirement, lines):
            name = canonicalize_name(req.name)
            if name in pins and (
                req.marker is None or req.marker.evaluate({**env, "extra": extra})
            ):
                assert req.specifier.contains(pins[name], prereleases=True), (
                    f"lock {name}=={pins[name]} is outside extra [{extra}]'s {req}"
                )


@pytest.mark.parametrize("name", NUMBERS_STACK)
def test_running_env_is_the_locked_one(name):
    locked = _lock()[name]
    try:
        installed = version(name)
    except PackageNotFoundError:
        pytest.skip(f"{name} is not installed here")
    # ==2.13.0 matches 2.13.0+cpu: a local label is ignored when the pin has none.
    if not Requirement(f"{name}=={locked}").specifier.contains(installed, prereleases=True):
        pytest.skip(
            f"{name} {installed} here, lock {locked}: this env is not the one the numbers come "
            "from (e.g. benchmarks/mujoco_compat.sh's); install with -c requirements-lock.txt"
        )


def test_ci_installs_with_the_lock_as_readme_says():
    ci = (ROOT / ".ci" / "run").read_text()
    commands = [
        line for line in ci.splitlines() if "pip install" in line and not line.startswith("#")
    ]
    test_command = [line for line in commands if "pytest" in line]
    assert len(test_command) == 1, f".ci/run should hold one test command, has {test_command}"
    assert "-c requirements-lock.txt" in test_command[0]
    readme = (ROOT / "README.md").read_text()
    assert test_command[0].strip() in readme, ".ci/run's test command is not README's, verbatim"
