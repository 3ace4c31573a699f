"""Exceptions raised by warp_dem, and the checks that raise ValueError for bad input."""

import contextlib
import math
import numbers
import warnings

import numpy as np


class SimulationUnstable(RuntimeError):
    """A run became unstable (NaN, runaway energy, particles leaving the scene, deep overlaps).

    Attributes:
        step: Step index at which the problem was detected.
        time: Simulated time at detection [s].
        what: Short name of the failed check (e.g. ``"non_finite"``).
        index: Particle (or contact) index involved, or -1 if not known.
        value: The offending value (e.g. the overlap ratio), or NaN.
        hint: What to change to avoid it.
        checkpoint: Path of the checkpoint written before raising, or None.
        world: World of the failure in a batched model (its particle's, or the world checked), or -1 (one world,
            or not known).
    """

    def __init__(self, message, *, step=-1, time=float("nan"), what="", index=-1,
                 value=float("nan"), hint="", checkpoint=None, world=-1):
        full = message
        if hint:
            full += f" Hint: {hint}"
        if checkpoint:
            full += f" (state saved to {checkpoint})"
        super().__init__(full)
        self.step = step
        self.time = time
        self.what = what
        self.index = index
        self.value = value
        self.hint = hint
        self.checkpoint = checkpoint
        self.world = world


class CapacityError(RuntimeError):
    """A contact buffer is too small for the run: the wall slots (they never grow), the contact list past the
    kernels' 32-bit index range, or a list overflowed within one check interval (its contacts would be lost)."""


class PlausibilityWarning(UserWarning):
    """A value inside the valid range but far outside what granular materials have, most often a unit slip
    (g/cm^3 for kg/m^3, GPa for Pa, mN/m for N/m, mm for m). Silence it where the value is meant:
    ``warnings.simplefilter("ignore", warp_dem.PlausibilityWarning)``."""


def warn_unless(condition, name, value, usual, hint, *, stacklevel=4):
    """Warn (:class:`PlausibilityWarning`) naming ``name``, its ``value``, the ``usual`` range and a unit ``hint``
    unless ``condition``. The default ``stacklevel`` points at the caller of a dataclass's constructor."""
    if not condition:
        warnings.warn(f"{name}={value!r} is outside the usual range {usual}: {hint}", PlausibilityWarning,
                      stacklevel=stacklevel)


@contextlib.contextmanager
def values_checked_already():
    """Silence :class:`PlausibilityWarning` within: for values derived from ones already warned about (a
    coarse-grained surface tension, the walls' copy of the grains' mu_r, a checkpoint's materials)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PlausibilityWarning)
        yield


def require(condition, name, value, valid):
    """Raise ``ValueError`` naming ``name``, its ``value`` and the ``valid`` range unless ``condition``."""
    if not condition:
        raise ValueError(f"{name}={value!r} is out of range; valid: {valid}")


def checked_points(value, name) -> np.ndarray:
    """``value`` as float64 points [m], shape [N, 3]; ``ValueError`` naming ``name.shape`` for another shape."""
    points = np.asarray(value, dtype=np.float64)
    require(points.ndim == 2 and points.shape[1] == 3, f"{name}.shape", points.shape, "[N, 3] [m]")
    return points


def checked_radii(value, n, name="radii") -> np.ndarray:
    """``value`` as float64 radii [m] of ``n`` particles, shape [n] (a scalar is every particle's, broadcast:
    read-only); ``ValueError`` naming ``name.shape`` for another shape."""
    radii = np.asarray(value, dtype=np.float64)
    require(radii.shape in ((), (n,)), f"{name}.shape", radii.shape, f"() or ({n},), one radius per position [m]")
    return np.broadcast_to(radii, (n,))


def checked_slot_edges(value, name="slot_edges") -> tuple:
    """``value`` as the slot's (x_left, x_right) [m] with x_right > x_left; ``ValueError`` naming ``name``."""
    ok = isinstance(value, (tuple, list)) or getattr(value, "shape", None) == (2,)
    require(ok and len(value) == 2 and is_real(value[0]) and is_real(value[1]) and float(value[1]) > float(value[0]),
            name, value, "(x_left, x_right) with x_right > x_left [m]")
    return float(value[0]), float(value[1])


def is_real(value) -> bool:
    """A real number (Python's or NumPy's, integers included), not a bool nor a string."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def is_finite(value) -> bool:
    """A finite real number (:func:`is_real`, not NaN or infinite)."""
    return is_real(value) and math.isfinite(value)


def is_whole(value) -> bool:
    """An integer (Python's or NumPy's), or a float with an integral value (``2e3`` from a grid); not a bool."""
    return not isinstance(value, bool) and (isinstance(value, numbers.Integral)
                                            or (isinstance(value, float) and value.is_integer()))
