"""Argument types shared by the ``warp-dem`` subcommands (no Warp import)."""

import argparse
import math


def _checked(name, convert, kind, ok, bound):
    """An argparse ``type``: ``convert(text)`` (else "``name`` must be ``kind``"), then ``ok(value)`` (else
    "``name`` must be ``bound``"); errors name the option ``name``."""

    def parse(text):
        try:
            v = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be {kind}, got {text!r}") from None
        if not ok(v):
            raise argparse.ArgumentTypeError(f"{name} must be {bound}, got {text!r}")
        return v

    return parse


def positive_float(name):
    """An argparse ``type`` accepting a finite number > 0; errors name the option ``name``."""
    return _checked(name, float, "a number", lambda v: math.isfinite(v) and v > 0, "> 0")


def nonneg_float(name):
    """An argparse ``type`` accepting a finite number >= 0; errors name the option ``name``."""
    return _checked(name, float, "a number", lambda v: math.isfinite(v) and v >= 0, ">= 0")


def fraction_float(name, why=""):
    """An argparse ``type`` accepting a number in (0, 1]; errors name the option ``name`` (and ``why``)."""
    return _checked(name, float, "a number", lambda v: 0 < v <= 1, f"in (0, 1]{why}")


def positive_int(name):
    """An argparse ``type`` accepting an integer >= 1; errors name the option ``name``."""
    return _checked(name, int, "an integer", lambda v: v >= 1, ">= 1")


def nonneg_int(name):
    """An argparse ``type`` accepting an integer >= 0; errors name the option ``name``."""
    return _checked(name, int, "an integer", lambda v: v >= 0, ">= 0")


def quiet_warp():
    """Keep Warp's banner and its module-load lines off the terminal (call before Warp initialises)."""
    import warp as wp

    wp.config.quiet = True
    if hasattr(wp, "LOG_WARNING"):  # Warp >= 1.19: module-load messages are INFO
        wp.config.log_level = wp.LOG_WARNING
