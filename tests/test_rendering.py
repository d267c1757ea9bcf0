"""GL backend choice: importing and stepping load no GL; rendering picks a backend lazily."""

import os
import subprocess
import sys
import textwrap

import pytest

from torchrl_extoken.envs import rendering
from torchrl_extoken.envs.rendering import RenderingUnavailableError, offscreen_backend
from torchrl_extoken.envs.suite.sim import BatchedSim

_GL_MODULES = ("mujoco.osmesa", "mujoco.egl", "OpenGL")


def _fresh_python(script: str, **env) -> subprocess.CompletedProcess:
    """Runs ``script`` in a new interpreter with MUJOCO_GL / PYOPENGL_PLATFORM unset."""
    base = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(script)], env={**base, **env},
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return proc


def test_import_and_state_only_steps_load_no_gl():
    out = _fresh_python(
        f"""
        import os, sys
        import torch
        import torchrl_extoken
        from torchrl_extoken.envs import LiberoLikeEnv
        env = LiberoLikeEnv("spatial", num_envs=2)
        td = env.reset()
        td.set("action", torch.zeros(2, 4))
        td = env.step(td)
        assert td["next", "observation", "state"].shape == (2, 31)
        print([m for m in {_GL_MODULES!r} if m in sys.modules])
        print(os.environ.get("MUJOCO_GL"))
        """
    ).stdout.splitlines()
    assert out[-2:] == ["[]", "None"]


@pytest.mark.rendering
def test_backend_chosen_at_first_renderer_after_mujoco_import():
    # mujoco is imported first, with MUJOCO_GL unset, so it binds the GLFW context; the
    # renderer must still come up offscreen, and leave mujoco's binding as it was
    out = _fresh_python(
        f"""
        import sys
        import mujoco
        import mujoco.renderer
        bound = mujoco.renderer.gl_context.GLContext
        assert not any(m in sys.modules for m in {_GL_MODULES!r})
        from torchrl_extoken.envs import LiberoLikeEnv
        from torchrl_extoken.envs.rendering import offscreen_backend
        env = LiberoLikeEnv("spatial", num_envs=2, from_pixels=True)
        image = env.reset()["observation", "image"]
        assert image.shape == (2, 3, 64, 64) and image.float().std() > 5, image.float().std()
        env.close()
        assert mujoco.renderer.gl_context.GLContext is bound
        print(offscreen_backend(), "mujoco." + offscreen_backend() in sys.modules)
        """
    ).stdout.splitlines()
    assert out[-1] in ("egl True", "osmesa True")


def test_no_backend_raises_clear_error(monkeypatch):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    monkeypatch.delitem(sys.modules, "mujoco.egl", raising=False)  # an earlier test's
    calls = []
    monkeypatch.setattr(rendering, "_load", lambda lib: calls.append(lib) or (None, "gone"))
    with pytest.raises(RenderingUnavailableError, match="EGL: gone; OSMesa: gone"):
        offscreen_backend()
    assert calls == ["EGL", "OSMesa"]  # EGL first, then OSMesa
    sim = BatchedSim(1)
    with pytest.raises(RenderingUnavailableError, match="libosmesa6"):
        sim.render()


def test_missing_library_names_its_debian_package(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    monkeypatch.setitem(rendering._LIBS, "OSMesa", ("NoSuchOSMesa", ("libNoSuch.so.8",),
                                                    "libosmesa6"))
    with pytest.raises(RenderingUnavailableError) as err:
        offscreen_backend()
    message = str(err.value)
    assert "MUJOCO_GL=osmesa" in message and "libNoSuch.so.8" in message
    assert "Debian package libosmesa6" in message and "EGL:" not in message  # user's choice only


def test_user_backend_is_respected(monkeypatch):
    monkeypatch.setattr(rendering, "_backend_problem", lambda backend: "")
    for value, backend in [("osmesa", "osmesa"), (" EGL ", "egl"), ("glx", "glfw")]:
        monkeypatch.setenv("MUJOCO_GL", value)
        assert offscreen_backend() == backend
    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.setenv("PYOPENGL_PLATFORM", "osmesa")
    assert offscreen_backend() == "osmesa"  # PyOpenGL is already committed to one platform
    monkeypatch.setenv("MUJOCO_GL", "vulkan")
    with pytest.raises(ValueError, match="MUJOCO_GL='vulkan'.*expected one of"):
        offscreen_backend()


def test_egl_without_vendor_driver_is_not_chosen():
    if rendering._load("EGL")[0] is None or rendering._load("OpenGL")[0] is None:
        pytest.skip("libEGL.so.1 or libOpenGL.so.0 does not load here")
    # glvnd's libEGL loads, but with no vendor library behind it no device initialises
    out = _fresh_python(
        """
        from torchrl_extoken.envs.rendering import _backend_problem
        print(_backend_problem("egl"))
        """,
        __EGL_VENDOR_LIBRARY_FILENAMES="/nonexistent/egl_vendor.json",
    ).stdout
    assert "no EGL device initialises" in out
