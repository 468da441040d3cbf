"""Shared ground: option dataclasses, the error family, stderr console, devices, the workspace layout,
cameras, image reading.
"""
