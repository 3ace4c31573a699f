"""Warp code only: contact terms, detection, forces and integration (no scenes, no files)."""
