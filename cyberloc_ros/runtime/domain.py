"""The ROS domain of a run: the user's (as every ROS 2 node picks it), or a private one reserved on this host.

``--domain-id N``, else ``$ROS_DOMAIN_ID``, else 0: a run publishes where the user's stack listens.
``--isolated`` takes a private domain instead, for benchmarks and tests: a closed graph whose
frames no other run on this host sees (two runs in one domain would each count, and localize,
the other's frames). Private domains are reserved with an advisory lock file per domain, held
for the run's lifetime and released by the kernel when the process exits, however it exits.
"""
from __future__ import annotations

import errno
import fcntl
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Mapping, Sequence

__all__ = ["DOMAIN_ENV", "ISOLATED_DOMAINS", "MAX_DOMAIN_ID", "DomainChoice", "DomainError", "choose_domain",
           "reserve_private_domain"]

DOMAIN_ENV = "ROS_DOMAIN_ID"
MAX_DOMAIN_ID = 232  # the largest domain whose Fast DDS ports fit (ROS 2 documents 0..232 on Linux)
# Private domains: above the 0..101 that ROS 2 recommends for hand-picked domains and clear of the test
# sessions' own 100..199 (test/conftest.py), so an isolated run does not land in a domain someone chose.
# (With the shipped shared-memory profile no UDP port is opened, so the higher domains' ports are no concern.)
ISOLATED_DOMAINS: Sequence[int] = range(200, MAX_DOMAIN_ID + 1)
_LOCK_DIR_NAME = "cyberloc-ros-domains"


class DomainError(ValueError):
    """A domain request that cannot be honoured (out of range, contradictory, or no private domain free)."""


@dataclass
class DomainChoice:
    """The domain a run uses, where the choice came from, and (for a private one) the lock that reserves it."""

    domain_id: int
    source: str  # "--domain-id", "$ROS_DOMAIN_ID", "default", "--isolated"
    _lock_fd: int | None = None

    @property
    def isolated(self) -> bool:
        """Whether this is a private domain reserved for the run."""
        return self.source == "--isolated"

    def release(self) -> None:
        """Give a private domain back (no-op for a user domain)."""
        fd, self._lock_fd = self._lock_fd, None
        if fd is not None:
            os.close(fd)  # closing the descriptor drops the flock

    def __enter__(self) -> "DomainChoice":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.release()


def _check_range(domain: int, what: str) -> int:
    if not 0 <= domain <= MAX_DOMAIN_ID:
        raise DomainError(f"{what} {domain} is not a ROS domain; choose one in 0..{MAX_DOMAIN_ID}")
    return domain


def choose_domain(requested: int | None = None, *, isolated: bool = False,
                  environ: Mapping[str, str] | None = None, lock_dir: Path | None = None) -> DomainChoice:
    """The run's domain: `requested` (``--domain-id``), else ``$ROS_DOMAIN_ID``, else 0; with `isolated`
    a private domain reserved on this host (release it, or use the result as a context manager)."""
    env = os.environ if environ is None else environ
    if isolated:
        if requested is not None:
            raise DomainError(f"--isolated and --domain-id {requested} contradict each other; pass one of them "
                              "(--isolated picks a private domain, --domain-id a given one)")
        return reserve_private_domain(lock_dir=lock_dir)
    if requested is not None:
        return DomainChoice(_check_range(int(requested), "--domain-id"), "--domain-id")
    raw = env.get(DOMAIN_ENV, "").strip()
    if raw:
        if not raw.isdigit():
            raise DomainError(f"${DOMAIN_ENV}={raw!r} is not a domain number; set it to one in 0..{MAX_DOMAIN_ID} "
                              "or unset it (domain 0)")
        return DomainChoice(_check_range(int(raw), f"${DOMAIN_ENV}"), f"${DOMAIN_ENV}")
    return DomainChoice(0, "default")


def _lock_dir(lock_dir: Path | None) -> Path:
    d = lock_dir if lock_dir is not None else Path(tempfile.gettempdir()) / _LOCK_DIR_NAME
    try:
        d.mkdir(parents=True, exist_ok=True)
        if lock_dir is None:  # shared by every user of the host: the DDS domains are
            os.chmod(d, 0o1777)
    except PermissionError:
        pass  # another user made it (and set its mode); the lock files are still usable
    except OSError as err:
        raise DomainError(f"cannot create the domain lock folder {d}: {err}; set TMPDIR to a writable folder or "
                          "pass --domain-id") from err
    return d


def reserve_private_domain(*, lock_dir: Path | None = None,
                           domains: Sequence[int] = ISOLATED_DOMAINS) -> DomainChoice:
    """Reserve the first free domain of `domains` (from an offset by this process id, so that runs started
    together do not queue on one lock); DomainError when every one is held by a live run."""
    d = _lock_dir(lock_dir)
    order = list(domains)
    start = os.getpid() % len(order)
    for domain in order[start:] + order[:start]:
        path = d / f"domain_{domain}.lock"
        try:
            fd = os.open(path, os.O_RDONLY | os.O_CREAT, 0o666)
        except OSError:
            continue  # e.g. another user's file without read permission: that domain is theirs
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            os.close(fd)
            if err.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                continue
            raise DomainError(f"cannot lock {path}: {err}; pass --domain-id instead of --isolated") from err
        return DomainChoice(domain, "--isolated", fd)
    raise DomainError(f"every private domain {order[0]}..{order[-1]} is held by a running --isolated run (lock "
                      f"files in {d}); wait for one to finish or pass --domain-id")
