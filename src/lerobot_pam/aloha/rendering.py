"""Headless MuJoCo rendering for gym_aloha: pick a working OpenGL backend, render cheaply.

MuJoCo and dm_control read ``MUJOCO_GL`` once, when they are imported. Unset, dm_control tries
GLFW first, which imports fine on a machine without a display and then fails at the first
render ("an OpenGL platform library has not been loaded into this process"). So, before
anything imports mujoco, :func:`ensure_mujoco_gl` sets ``MUJOCO_GL`` when it is unset and no
display is available: ``egl`` when libEGL exposes a device that initializes (a GPU, or Mesa's
software device llvmpipe on a CPU-only machine), else ``osmesa`` when libOSMesa is installed.
The probe is a few ctypes calls (milliseconds), no subprocess. An explicit ``MUJOCO_GL`` is
always left alone.

What the probe needs from the system (Debian/Ubuntu): ``libegl1 libegl-mesa0 libgl1-mesa-dri
libopengl0`` (EGL with Mesa's software device), or ``libosmesa6`` for the OSMesa fallback.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import importlib.util
import os
import sys

EGL_PLATFORM_DEVICE_EXT = 0x313F
EGL_VERSION = 0x3054
_CHOSEN: list[str | None] = []  # memo of the first decision in this process


def egl_works() -> bool:
    """True if libEGL lists a device whose display initializes (what MuJoCo's EGL backend does)."""
    try:
        egl = ctypes.CDLL("libEGL.so.1")
    except OSError:
        return False
    try:
        get_proc = egl.eglGetProcAddress
        get_proc.restype = ctypes.c_void_p
        get_proc.argtypes = [ctypes.c_char_p]
        query_address = get_proc(b"eglQueryDevicesEXT")
        display_address = get_proc(b"eglGetPlatformDisplayEXT")
        if not query_address or not display_address:
            return False
        query_devices = ctypes.CFUNCTYPE(
            ctypes.c_uint, ctypes.c_int, ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_int)
        )(query_address)
        get_display = ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.c_uint, ctypes.c_void_p, ctypes.c_void_p)(
            display_address
        )
        egl.eglInitialize.restype = ctypes.c_uint
        egl.eglInitialize.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
        egl.eglTerminate.argtypes = [ctypes.c_void_p]
        egl.eglQueryString.restype = ctypes.c_char_p
        egl.eglQueryString.argtypes = [ctypes.c_void_p, ctypes.c_int]
        devices = (ctypes.c_void_p * 16)()
        count = ctypes.c_int(0)
        if not query_devices(16, devices, ctypes.byref(count)):
            return False
        for device in devices[: count.value]:
            display = get_display(EGL_PLATFORM_DEVICE_EXT, device, None)
            if not display:
                continue
            # A device display is one per process: if MuJoCo already initialized it, it works and is in
            # use, and terminating it here would break every later render in this process.
            if egl.eglQueryString(display, EGL_VERSION):
                return True
            if egl.eglInitialize(display, None, None):
                egl.eglTerminate(display)
                return True
    except (AttributeError, OSError):
        return False
    return False


def osmesa_works() -> bool:
    """True if libOSMesa can be loaded (PyOpenGL's OSMesa platform needs nothing else)."""
    for name in filter(None, (ctypes.util.find_library("OSMesa"), "libOSMesa.so.8", "libOSMesa.so")):
        try:
            ctypes.CDLL(name)
            return True
        except OSError:
            continue
    return False


def _has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) or sys.platform != "linux"


def ensure_mujoco_gl() -> str | None:
    """Set ``MUJOCO_GL`` for headless rendering if it is unset; returns the backend in effect.

    Leaves an explicit ``MUJOCO_GL`` alone, and leaves it unset where a display exists (GLFW
    works there) or where mujoco is not installed. Call it before mujoco / dm_control /
    gym_aloha are imported; later calls only report. If mujoco is already imported the
    variable is not touched (it would have no effect).
    """
    if os.environ.get("MUJOCO_GL"):
        return os.environ["MUJOCO_GL"]
    if _CHOSEN:
        return _CHOSEN[0]
    chosen = None
    if "mujoco" not in sys.modules and not _has_display() and importlib.util.find_spec("mujoco") is not None:
        if egl_works():
            chosen = "egl"
        elif osmesa_works():
            chosen = "osmesa"
        if chosen is not None:
            os.environ["MUJOCO_GL"] = chosen
    _CHOSEN.append(chosen)
    return chosen


def rendering_problem() -> str | None:
    """None if gym_aloha can render here, else a one-line reason (for skips and error messages)."""
    ensure_mujoco_gl()
    if importlib.util.find_spec("gym_aloha") is None:
        return "gym_aloha is not installed (pip install 'lerobot[aloha]')"
    backend = os.environ.get("MUJOCO_GL")
    if backend is None and not _has_display():
        return (
            "no headless OpenGL backend: install EGL (apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri "
            "libopengl0) or OSMesa (libosmesa6), or set MUJOCO_GL"
        )
    try:
        from dm_control import mujoco as dm_mujoco

        physics = dm_mujoco.Physics.from_xml_string(
            "<mujoco><worldbody><geom size='.1'/></worldbody></mujoco>"
        )
        physics.render(height=8, width=8)
    except Exception as error:  # any GL failure means no rendering
        return f"MuJoCo cannot render with MUJOCO_GL={backend}: {type(error).__name__}: {error}"
    return None


def downsample(image, height: int, width: int):
    """Area-average an (H, W, 3) uint8 image down to (height, width) when H, W are integer multiples,
    else resize with PIL's box filter; what torchvision's antialiased Resize does to env frames."""
    import numpy as np

    h, w = image.shape[:2]
    if (h, w) == (height, width):
        return image
    if h % height == 0 and w % width == 0:
        fh, fw = h // height, w // width
        pooled = image.reshape(height, fh, width, fw, -1).astype(np.float32).mean(axis=(1, 3))
        return np.clip(pooled + 0.5, 0, 255).astype(np.uint8)
    from PIL import Image

    return np.asarray(Image.fromarray(image).resize((width, height), Image.BOX))
