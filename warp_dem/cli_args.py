"""Argument types shared by the ``warp-dem`` subcommands (no Warp import)."""

import argparse
import math


def positive_float(name):
    """An argparse ``type`` accepting a finite number > 0; errors name the option ``name``."""

    def parse(text):
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not (math.isfinite(v) and v > 0):
            raise argparse.ArgumentTypeError(f"{name} must be > 0, got {text!r}")
        return v

    return parse


def nonneg_int(name):
    """An argparse ``type`` accepting an integer >= 0; errors name the option ``name``."""

    def parse(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from None
        if v < 0:
            raise argparse.ArgumentTypeError(f"{name} must be >= 0, got {text!r}")
        return v

    return parse


def quiet_warp():
    """Keep Warp's banner and its module-load lines off the terminal (call before Warp initialises)."""
    import warp as wp

    wp.config.quiet = True
    if hasattr(wp, "LOG_WARNING"):  # Warp >= 1.19: module-load messages are INFO
        wp.config.log_level = wp.LOG_WARNING
