"""Host-local DDS: point Fast DDS at the shipped shared-memory-only profile unless the user chose one."""
from __future__ import annotations

import os
import warnings
from importlib import resources
from pathlib import Path
from typing import MutableMapping

__all__ = ["NETWORK_OPT_OUT_ENV", "PROFILE_ENV", "default_profile_path", "ensure_host_local_dds"]

PROFILE_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"
NETWORK_OPT_OUT_ENV = "CYBERLOC_NETWORK_DDS"
_DISCOVERY_RANGE_ENV = "ROS_AUTOMATIC_DISCOVERY_RANGE"


def default_profile_path() -> Path:
    """Return the path of the shared-memory-only Fast DDS profile shipped in the package."""
    return Path(str(resources.files("cyberloc_ros") / "config" / "fastdds_shm_only.xml"))


def ensure_host_local_dds(environ: MutableMapping[str, str] | None = None) -> str | None:
    """Set FASTRTPS_DEFAULT_PROFILES_FILE to the shipped SHM-only profile unless the user chose.

    Must run before rclpy creates its first context. Returns the profile in effect, or None
    when the user opted into normal network DDS with ``CYBERLOC_NETWORK_DDS=1``.
    """
    env = os.environ if environ is None else environ
    if env.get(NETWORK_OPT_OUT_ENV, "") not in ("", "0"):
        return env.get(PROFILE_ENV) or None
    if not env.get(PROFILE_ENV):
        profile = default_profile_path()
        if not profile.is_file():
            raise FileNotFoundError(
                f"shared-memory DDS profile {profile} is missing from the installed package; "
                f"reinstall cyberloc_ros or set {PROFILE_ENV} to a profile of your own"
            )
        env[PROFILE_ENV] = str(profile)
    if env.get(_DISCOVERY_RANGE_ENV, "").upper() == "LOCALHOST":
        # rmw_fastrtps re-enables UDP transports for this setting, defeating the SHM-only profile.
        warnings.warn(
            f"{_DISCOVERY_RANGE_ENV}=LOCALHOST re-enables UDP; ignoring it (the SHM-only "
            f"profile already keeps DDS on this host). Set {NETWORK_OPT_OUT_ENV}=1 for network DDS.",
            stacklevel=2,
        )
        del env[_DISCOVERY_RANGE_ENV]
    return env[PROFILE_ENV]
