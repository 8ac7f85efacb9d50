"""The bus a test rig's nodes share (``BusHost``), chosen as `abs-hil run` chooses it.

Kept apart so that the bus selection has one place to follow the runner's (a new default bus changes here and
in ``plant_hil.runs.runner`` only).
"""

from __future__ import annotations

import dataclasses
import uuid
from pathlib import Path

from ecu.comms.bus import private_run_spec, release_run_spec, resolve_bus_spec
from plant_hil.runs.bus_claim import BusClaim, claim_bus


def default_bus() -> str | None:
    """The bus `abs-hil run` uses when none is given (``RunOptions.bus``)."""
    from plant_hil.runs.runner import RunOptions

    for f in dataclasses.fields(RunOptions):
        if f.name == "bus":
            return f.default
    return None


class BusHost:
    """The bus the rig's nodes share: a spec for ``open_bus`` and, where the bus needs one, its server.

    Follows ``abs-hil run``: ``remote`` without a URL starts a python-can-remote server on 127.0.0.1 (free
    port); ``virtual`` and ``unixdgram`` get a channel of their own (``lockstep``: senders wait for room rather
    than drop, as in `abs-hil run --lockstep`); anything else (``socketcan:vcan0``, ``remote:URL``) is used as
    it is.  While a rig runs on it (``acquire()`` .. ``release()``), a SocketCAN link is claimed
    (``plant_hil.runs.bus_claim``): a second rig or run on it at once is refused, naming the holder; between
    rigs a session's host holds nothing, so a run may use the link then.  A context manager; ``close()`` stops
    the server and frees the claim.
    """

    def __init__(self, spec: str | None = None, *, workdir: Path | None = None, lockstep: bool = False):
        spec = spec if spec is not None else default_bus()
        self.requested = spec
        self.server = None
        parsed = resolve_bus_spec(spec)
        self.interface = parsed.interface
        if spec == "remote":
            from plant_hil.nodes.bus_server import BusServer

            log = workdir / "bus_server.log" if workdir is not None else None
            self.server = BusServer(log_path=log).start()
            self.spec = f"remote:{self.server.url}"
        elif parsed.interface == "virtual":
            chan = (spec or "").partition(":")[2]
            self.spec = f"virtual:{chan or 'abs-test-' + uuid.uuid4().hex[:8]}"
        elif spec == "unixdgram":
            # the rig's own channel, as `abs-hil run` gives each run one; removed again in close()
            self.spec = private_run_spec(spec, lockstep=lockstep)
        else:
            self.spec = str(spec) if spec else str(parsed)
        self.claim: BusClaim | None = None
        self._users = 0

    def acquire(self) -> None:
        """A rig starts on this host: the link is claimed while any rig uses it (``BusInUse`` if another run or
        rig holds it)."""
        if self._users == 0:
            self.claim = claim_bus(self.spec, "test rig")
        self._users += 1

    def release(self) -> None:
        """A rig that ``acquire``d this host has stopped; the last one frees the claim."""
        self._users = max(0, self._users - 1)
        if self._users == 0 and self.claim is not None:
            self.claim.release()
            self.claim = None

    def pids(self) -> list[int]:
        """The bus server's process, if this host started one."""
        return [self.server.pid] if self.server is not None and self.server.pid else []

    @property
    def in_process(self) -> bool:
        return self.interface == "virtual"

    def close(self) -> None:
        if self.server is not None:
            self.server.stop()
            self.server = None
        release_run_spec(self.spec)
        self._users = 1
        self.release()

    def __enter__(self) -> BusHost:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"BusHost({self.spec})"
