"""The directory behind a ``unixdgram`` bus channel (``ecu.comms.unixbus``): where it is, who may use it, and
its removal once everyone has left.

Access: only processes of the same user can join. The channel directory is created ``0700`` and a bus refuses to
use a directory that is not owned by the current user or is accessible to group/others (binding a socket in it
needs write+search permission on it; sending to a socket needs write permission on the socket file, created
``0600``). Root bypasses file permissions, as everywhere.

Channels: a name (``abs``) is a directory under ``$ABS_CANBUS_DIR``, else ``$XDG_RUNTIME_DIR/pycan-unixdgram``,
else ``/tmp/pycan-unixdgram-<uid>``; a channel containing ``/`` is used as the directory itself. Options may follow
the channel as a query (``abs?tx_block_s=2&rx_queue_size=100000``), so that they pass through tools that only take
a channel string (``python -m can.logger -c``). The last participant to leave removes the empty directory.
"""

from __future__ import annotations

import contextlib
import os
import stat
from pathlib import Path

from can.exceptions import CanInitializationError

from ecu.comms.unixbus_filters import is_filter_file

ENV_BASE_DIR = "ABS_CANBUS_DIR"
SUFFIX = ".sock"
MAX_DGRAM_QLEN_PATH = Path("/proc/sys/net/unix/max_dgram_qlen")


def base_dir() -> Path:
    env = os.environ.get(ENV_BASE_DIR, "").strip()
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_RUNTIME_DIR", "").strip()
    if xdg and os.path.isdir(xdg):
        return Path(xdg) / "pycan-unixdgram"
    return Path(f"/tmp/pycan-unixdgram-{os.getuid()}")


def channel_names() -> list[str]:
    """The channels (bus directories) of this user now, for python-can's interface detection."""
    try:
        return [p.name for p in base_dir().iterdir() if p.is_dir()]
    except OSError:
        return []


def split_channel(channel: str) -> tuple[str, dict[str, str]]:
    """``abs?tx_block_s=2&rx_queue_size=100000`` -> ("abs", {"tx_block_s": "2", "rx_queue_size": "100000"})."""
    name, _, query = str(channel).partition("?")
    return name, dict(kv.partition("=")[::2] for kv in query.split("&") if kv)


def channel_dir(channel: str) -> Path:
    """Directory of bus ``channel`` (see module doc)."""
    channel = str(channel).strip()
    if not channel:
        raise ValueError("unixdgram: empty channel name")
    if "/" in channel:
        return Path(channel).expanduser()
    if channel in (".", ".."):
        raise ValueError(f"unixdgram: invalid channel name {channel!r}")
    return base_dir() / channel


def check_private(p: Path) -> None:
    st = os.lstat(p)
    if not stat.S_ISDIR(st.st_mode):
        raise CanInitializationError(f"unixdgram: {p} is not a directory")
    if st.st_uid != os.getuid():
        raise CanInitializationError(f"unixdgram: bus directory {p} belongs to uid {st.st_uid}, not to this "
                                     f"user ({os.getuid()}): only the same user's processes may share a bus")
    if st.st_mode & 0o077:
        raise CanInitializationError(f"unixdgram: bus directory {p} has mode {stat.S_IMODE(st.st_mode):04o}; "
                                     f"it must be private (chmod 700 {p}): only the same user's processes may "
                                     f"share a bus")


def private_dir(path: Path, named: bool) -> None:
    """Create ``path`` 0700 (and, for a named channel, its base 0700), and check that both are ours and private."""
    try:
        if named:
            path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
            check_private(path.parent)
        path.mkdir(mode=0o700, exist_ok=True)
    except OSError as exc:
        raise CanInitializationError(f"unixdgram: cannot create bus directory {path}: {exc}") from exc
    check_private(path)


def remove_channel(channel: str) -> None:
    """Remove bus ``channel``'s directory once every participant has left: the socket files a killed participant
    leaves behind (nobody is left to find them stale), their filter files, and the directory itself. Only our own
    private directory holding nothing but those is removed; anything else is left alone."""
    path = channel_dir(channel.partition("?")[0])
    try:
        check_private(path)
        entries = list(path.iterdir())
    except (OSError, CanInitializationError):
        return
    wire = path / "wire"  # a timed bus's shared wire state (ecu.comms.wire): a regular file of ours
    if any(not stat.S_ISSOCK(os.lstat(e).st_mode) and not ((e == wire or is_filter_file(e.name))
                                                            and stat.S_ISREG(os.lstat(e).st_mode))
           for e in entries):
        return
    for e in entries:
        with contextlib.suppress(OSError):
            e.unlink()
    with contextlib.suppress(OSError):
        path.rmdir()


def max_dgram_qlen() -> int | None:
    try:
        return int(MAX_DGRAM_QLEN_PATH.read_text())
    except (OSError, ValueError):
        return None
