"""Choosing MuJoCo's OpenGL backend before mujoco / dm_control are imported (both read MUJOCO_GL at import
time): EGL, then OSMesa, probed in a subprocess; errors name the Debian package to install.
"""
from __future__ import annotations

import ctypes
import os
import subprocess
import sys
import warnings
from typing import Sequence




class GLBackendError(RuntimeError):
    """No working OpenGL backend for MuJoCo offscreen rendering was found."""



# --------------------------------------------------------------------------
# OpenGL backend selection
# --------------------------------------------------------------------------

_DEFAULT_GL_CANDIDATES = ("egl", "osmesa")
_GL_CACHE: dict[tuple[str, ...], str] = {}

_GL_PROBE = """
import mujoco
model = mujoco.MjModel.from_xml_string(
    '<mujoco><worldbody><light pos="0 0 3"/><geom type="sphere" size="0.1"/>'
    '</worldbody></mujoco>')
data = mujoco.MjData(model)
mujoco.mj_forward(model, data)
renderer = mujoco.Renderer(model, 8, 8)
renderer.update_scene(data)
pixels = renderer.render()
assert pixels.shape == (8, 8, 3), pixels.shape
renderer.close()
print("ok")
"""


def _set_backend_env(backend: str) -> None:
    os.environ["MUJOCO_GL"] = backend
    if backend in ("egl", "osmesa"):
        os.environ["PYOPENGL_PLATFORM"] = backend


# MUJOCO_GL backend -> (the library PyOpenGL loads for it, the Debian/Ubuntu package that installs it, the other
# backend to suggest)
_GL_LIBRARIES = {"osmesa": ("OSMesa", "libosmesa6", "egl"), "egl": ("EGL", "libegl1", "osmesa")}


def _library_loads(name: str) -> bool:
    """Whether lib<name>.so (or a versioned lib<name>.so.N) loads, the names PyOpenGL's loader tries."""
    base = f"lib{name}.so"
    for filename in [base] + [f"{base}.{i}" for i in range(9, -1, -1)]:
        try:
            ctypes.CDLL(filename)
            return True
        except OSError:
            continue
    return False


def check_gl_library(backend: str) -> None:
    """Raise a one-line `GLBackendError` if ``MUJOCO_GL=backend`` needs a library that cannot be loaded
    (otherwise the first render fails deep in PyOpenGL with a NullFunctionError)."""
    if backend not in _GL_LIBRARIES or not sys.platform.startswith("linux"):
        return
    lib, package, other = _GL_LIBRARIES[backend]
    if not _library_loads(lib):
        raise GLBackendError(
            f"MUJOCO_GL={backend} needs the lib{lib} library, which is not installed (or not on the library "
            f"path): install it (Debian/Ubuntu: apt-get install {package}), or set MUJOCO_GL={other}, or unset "
            "MUJOCO_GL to let ambs_jax probe for a working backend")


def renderer_error(e: BaseException) -> GLBackendError:
    """The one-line GLBackendError for an OpenGL failure creating a ``mujoco.Renderer``."""
    backend = os.environ.get("MUJOCO_GL", "?")
    hint = ""
    if backend in _GL_LIBRARIES:
        lib, package, other = _GL_LIBRARIES[backend]
        hint = f" (Debian/Ubuntu: apt-get install {package}), or set MUJOCO_GL={other}"
    first = str(e).strip().split("\n")[0][:300]
    return GLBackendError(f"MUJOCO_GL={backend}: MuJoCo cannot create an OpenGL renderer ({type(e).__name__}: "
                          f"{first}): install a working OpenGL library for it{hint}")


def ensure_gl_backend(candidates: Sequence[str] = _DEFAULT_GL_CANDIDATES, timeout_s: float = 120.0) -> str:
    """Select a working headless OpenGL backend for MuJoCo and return its name.

    If ``MUJOCO_GL`` is already set in ``os.environ`` it is respected as is (only
    checked, for ``egl`` and ``osmesa``, that the library it needs loads).
    Otherwise each candidate (default: ``"egl"``, then ``"osmesa"``) is tried in a
    short subprocess that creates a tiny ``mujoco.Renderer`` and renders once;
    the first that works is written to ``os.environ["MUJOCO_GL"]`` (and
    ``PYOPENGL_PLATFORM``) and cached for the process.

    Must be called before ``mujoco`` / ``dm_control`` are imported, since they
    read ``MUJOCO_GL`` at import time.

    Raises:
      GLBackendError: if no candidate works; the message says what to install
        and includes the stderr of the failed attempts. Also (one line) if the
        preset ``MUJOCO_GL`` needs a library that is not installed.
    """
    preset = os.environ.get("MUJOCO_GL")
    if preset:
        check_gl_library(preset)
        return preset
    key = tuple(candidates)
    if key in _GL_CACHE:
        _set_backend_env(_GL_CACHE[key])
        return _GL_CACHE[key]

    failures: list[str] = []
    for backend in key:
        env = dict(os.environ)
        env["MUJOCO_GL"] = backend
        if backend in ("egl", "osmesa"):
            env["PYOPENGL_PLATFORM"] = backend
        else:
            env.pop("PYOPENGL_PLATFORM", None)
        try:
            proc = subprocess.run(
                [sys.executable, "-c", _GL_PROBE],
                env=env,
                capture_output=True,
                text=True,
                timeout=timeout_s,
            )
        except subprocess.TimeoutExpired:
            failures.append(f"--- MUJOCO_GL={backend}: timed out after {timeout_s:.0f} s")
            continue
        if proc.returncode == 0 and "ok" in proc.stdout:
            if "mujoco" in sys.modules or "dm_control" in sys.modules:
                warnings.warn(
                    "mujoco/dm_control were imported before ensure_gl_backend() chose "
                    f"MUJOCO_GL={backend!r}; they may already have picked another backend.",
                    RuntimeWarning,
                    stacklevel=2,
                )
            _set_backend_env(backend)
            _GL_CACHE[key] = backend
            return backend
        stderr = (proc.stderr or "").strip()
        if len(stderr) > 2000:
            stderr = "...\n" + stderr[-2000:]
        failures.append(f"--- MUJOCO_GL={backend}: exit code {proc.returncode}\n{stderr}")

    raise GLBackendError(
        "No working OpenGL backend for MuJoCo offscreen rendering "
        f"(tried MUJOCO_GL in {list(key)}).\n"
        "Install one of:\n"
        "  * EGL (preferred):  Debian/Ubuntu `apt-get install libegl1 libgl1` "
        "(on NVIDIA GPU machines the driver's EGL library, libnvidia-egl / libEGL_nvidia, is used)\n"
        "  * OSMesa (CPU):     Debian/Ubuntu `apt-get install libosmesa6`\n"
        "or set MUJOCO_GL yourself (egl, osmesa or glfw) to skip this probe.\n"
        "Failed attempts:\n" + "\n".join(failures)
    )
