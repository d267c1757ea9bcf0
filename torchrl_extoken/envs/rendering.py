"""The offscreen GL backend for MuJoCo rendering, chosen when the first renderer is made.

State-only pipelines never render, so importing this package loads no GL library and
sets no ``MUJOCO_GL``. A backend is only picked by :func:`make_renderer` (used by
``LiberoLikeEnv(from_pixels=True)``, ``generate_demos(render=True)`` and the gymnasium
env's ``rgb_array`` mode):

* ``MUJOCO_GL`` set by the user (``egl``, ``osmesa``, ``glfw``/``glx``) is respected;
* otherwise the first of :data:`BACKENDS` (EGL, then OSMesa) whose library loads and
  works here is used;
* if none does, :class:`RenderingUnavailableError` names the missing libraries and the
  Debian packages that provide them.

mujoco (3.3 and 4.x alike) reads ``MUJOCO_GL`` once, at ``import mujoco``, and binds the
matching ``GLContext`` class in its ``gl_context`` module; ``mujoco.Renderer`` takes no
context argument and instantiates that class. Setting the variable after the import
therefore changes nothing, so :func:`make_renderer` imports the chosen backend's
``GLContext`` itself and hands it to that one ``Renderer``.

Example:
    >>> from torchrl_extoken.envs import LiberoLikeEnv
    >>> if rendering_unavailable_reason() is None:  # else the reason says what to install
    ...     env = LiberoLikeEnv("spatial", num_envs=1, from_pixels=True)
    ...     assert env.reset()["observation", "image"].shape == (1, 3, 64, 64)
    ...     env.close()
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import sys

__all__ = [
    "BACKENDS",
    "RenderingUnavailableError",
    "offscreen_backend",
    "rendering_unavailable_reason",
    "make_renderer",
]

#: offscreen backends tried, in order, when ``MUJOCO_GL`` is unset
BACKENDS: tuple[str, ...] = ("egl", "osmesa")
# MUJOCO_GL values mujoco accepts on Linux, mapped to the mujoco module holding the context
_USER_BACKENDS = {"egl": "egl", "osmesa": "osmesa", "glfw": "glfw", "glx": "glfw"}
# (library name for find_library, sonames to try, Debian package)
_LIBS = {
    "EGL": ("EGL", ("libEGL.so.1", "libEGL.so"), "libegl1"),
    "OpenGL": ("OpenGL", ("libOpenGL.so.0", "libGL.so.1", "libGL.so"), "libopengl0"),
    "OSMesa": ("OSMesa", ("libOSMesa.so.8", "libOSMesa.so.6", "libOSMesa.so"), "libosmesa6"),
}
_EGL_PLATFORM_DEVICE_EXT = 0x313F


class RenderingUnavailableError(RuntimeError):
    """No offscreen OpenGL backend works on this machine (or the one ``MUJOCO_GL`` names)."""


def _load(lib: str) -> tuple[ctypes.CDLL | None, str]:
    """``(library, "")`` if ``lib`` loads, else ``(None, why)``.

    ``find_library`` alone is not enough: it reads the linker cache, which still lists a
    library whose file is gone or unreadable, so every candidate is really loaded.
    """
    name, sonames, package = _LIBS[lib]
    found = ctypes.util.find_library(name)
    errors = []
    for soname in dict.fromkeys(([found] if found else []) + list(sonames)):
        try:
            return ctypes.CDLL(soname), ""
        except OSError as e:
            errors.append(str(e))
    return None, f"{sonames[0]} does not load (Debian package {package}): {errors[0]}"


def _egl_device_works(egl: ctypes.CDLL) -> bool:
    """Whether an EGL device display initialises, the way mujoco's EGL context asks for one.

    libEGL (glvnd) is often installed with no vendor driver behind it; it then loads fine
    but offers no device, and mujoco fails only once a context is made.
    """
    get_proc = egl.eglGetProcAddress
    get_proc.restype, get_proc.argtypes = ctypes.c_void_p, [ctypes.c_char_p]
    query_ptr = get_proc(b"eglQueryDevicesEXT")
    display_ptr = get_proc(b"eglGetPlatformDisplayEXT")
    if not query_ptr or not display_ptr:
        return False
    query = ctypes.CFUNCTYPE(
        ctypes.c_uint, ctypes.c_int, ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_int)
    )(query_ptr)
    get_display = ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.c_uint, ctypes.c_void_p,
                                   ctypes.c_void_p)(display_ptr)
    egl.eglInitialize.restype = ctypes.c_uint
    egl.eglInitialize.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
    devices, count = (ctypes.c_void_p * 16)(), ctypes.c_int(0)
    if not query(16, devices, ctypes.byref(count)):
        return False
    for device in devices[: count.value]:
        display = get_display(_EGL_PLATFORM_DEVICE_EXT, device, None)
        # Left initialised on purpose: a device has one display handle per process and
        # EGL does not count initialisations, so eglTerminate here would also end the
        # display mujoco's EGL context gets for the same device.
        if display and egl.eglInitialize(display, None, None):
            return True
    return False


def _backend_problem(backend: str) -> str:
    """``""`` if ``backend`` can make an offscreen context here, else why not."""
    if backend == "egl":
        if "mujoco.egl" in sys.modules:
            return ""  # it initialised its EGL display when imported
        egl, why = _load("EGL")
        if egl is None:
            return f"EGL: {why}"
        gl, why = _load("OpenGL")
        if gl is None:
            return f"EGL: {why}"
        if not _egl_device_works(egl):
            return ("EGL: libEGL.so.1 loads but no EGL device initialises (no vendor driver: "
                    "Debian package libegl-mesa0, or a GPU driver)")
        return ""
    if backend == "osmesa":
        osmesa, why = _load("OSMesa")
        return f"OSMesa: {why}" if osmesa is None else ""
    return ""  # glfw needs a display; only the user can know there is one


def offscreen_backend() -> str:
    """The GL backend :func:`make_renderer` would use here.

    ``MUJOCO_GL`` wins when set; then ``PYOPENGL_PLATFORM`` (PyOpenGL serves one platform
    per process, so a program already set up for one cannot switch); otherwise the first
    of :data:`BACKENDS` that works.

    Returns:
        ``"egl"``, ``"osmesa"`` or ``"glfw"``.

    Raises:
        ValueError: ``MUJOCO_GL`` names no backend mujoco can render offscreen with.
        RenderingUnavailableError: the chosen backend, or every candidate, cannot work
            here; the message names the missing library and its Debian package.

    Example:
        >>> try:
        ...     backend = offscreen_backend()
        ... except RenderingUnavailableError:
        ...     backend = None
        >>> backend in ("egl", "osmesa", "glfw", None)
        True
    """
    user = os.environ.get("MUJOCO_GL", "").strip().lower()
    if user:
        if user not in _USER_BACKENDS:
            raise ValueError(
                f"MUJOCO_GL={user!r} is not a backend for offscreen rendering: expected one "
                f"of {sorted(_USER_BACKENDS)}, or unset to choose one automatically."
            )
        candidates = [_USER_BACKENDS[user]]
        origin = f"MUJOCO_GL={user}"
    else:
        platform = os.environ.get("PYOPENGL_PLATFORM", "").strip().lower()
        candidates = [platform] if platform in BACKENDS else list(BACKENDS)
        origin = f"PYOPENGL_PLATFORM={platform}" if platform in BACKENDS else "MUJOCO_GL unset"
    problems = []
    for backend in candidates:
        problem = _backend_problem(backend)
        if not problem:
            return backend
        problems.append(problem)
    raise RenderingUnavailableError(
        f"No offscreen OpenGL backend for MuJoCo rendering ({origin}): "
        + "; ".join(problems)
        + ". Install one (e.g. `apt-get install libosmesa6`, or `libegl1` with a driver), or "
        "set MUJOCO_GL to a backend that works here. State-only use (from_pixels=False) "
        "needs no GL."
    )


def rendering_unavailable_reason() -> str | None:
    """``None`` if rendering works here, else the error :func:`make_renderer` would raise.

    For skip reasons and checks that must not raise.

    Example:
        >>> reason = rendering_unavailable_reason()
        >>> reason is None or "offscreen" in reason
        True
    """
    try:
        offscreen_backend()
    except (RenderingUnavailableError, ValueError) as e:
        return str(e)
    return None


def _context_class(backend: str):
    if backend == "egl":
        from mujoco.egl import GLContext
    elif backend == "osmesa":
        from mujoco.osmesa import GLContext
    else:
        from mujoco.glfw import GLContext
    return GLContext


@contextlib.contextmanager
def _renderer_context(cls):
    """Makes ``mujoco.Renderer`` instantiate ``cls`` for the renderers made inside.

    The swap is undone on exit: a renderer keeps its context object, and nothing else in
    the process sees a changed mujoco.
    """
    import mujoco

    # mujoco 3.x: mujoco.renderer.gl_context; 4.x: mujoco.rendering.classic.gl_context
    module = getattr(sys.modules[mujoco.Renderer.__module__], "gl_context", None)
    if module is None:
        raise RuntimeError(
            f"mujoco {mujoco.__version__}: {mujoco.Renderer.__module__} has no gl_context, so "
            "the GL backend cannot be chosen after import; set MUJOCO_GL before importing "
            "mujoco."
        )
    missing = object()
    saved = module.__dict__.get("GLContext", missing)
    module.GLContext = cls
    try:
        yield
    finally:
        if saved is missing:
            del module.GLContext
        else:
            module.GLContext = saved


def make_renderer(model, height: int, width: int):
    """A ``mujoco.Renderer`` on the backend :func:`offscreen_backend` picks.

    Works whether or not mujoco was imported before, and with ``MUJOCO_GL`` unset.

    Args:
        model: the ``mujoco.MjModel`` to render.
        height: image height in pixels.
        width: image width in pixels.

    Returns:
        A ``mujoco.Renderer``; close it with ``.close()``.

    Raises:
        RenderingUnavailableError: no offscreen backend works here (see
            :func:`offscreen_backend`).

    Example:
        >>> import mujoco
        >>> model = mujoco.MjModel.from_xml_string(
        ...     "<mujoco><worldbody><geom size='.1'/></worldbody></mujoco>")
        >>> if rendering_unavailable_reason() is None:
        ...     renderer = make_renderer(model, 32, 32)
        ...     renderer.update_scene(mujoco.MjData(model))
        ...     assert renderer.render().shape == (32, 32, 3)
        ...     renderer.close()
    """
    import mujoco

    cls = _context_class(offscreen_backend())
    with _renderer_context(cls):
        return mujoco.Renderer(model, height=height, width=width)
