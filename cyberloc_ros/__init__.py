"""CyberLoc-ROS core: long-term multi-session visual localization, importable without ROS."""
from __future__ import annotations

__all__ = ["__version__"]

__version__ = "0.1.0"
