"""Where the heavy loops run: ``local`` (this process and its DataLoader workers: the default) or ``ray``.

``--engine ray`` runs embedding (a Ray Data pipeline with the model in an actor pool) and the sharded index
build (one Faiss task per shard) on a Ray cluster: the one at ``--ray-address`` (default: the
``RAY_ADDRESS`` environment variable), else a Ray started on this machine for the run and stopped after it.
Ray is an optional extra (``pip install -e ".[ray]"``); nothing imports it unless ``--engine ray`` is
given, so the local default is exactly what it was before the engine existed.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from placerec.core.errors import OptionError, PlacerecError

log = logging.getLogger(__name__)

ENGINES = ("local", "ray")
RAY_EXTRA = 'pip install "placerec[ray]" (in a source checkout: pip install -e ".[ray]")'


@dataclass(frozen=True)
class Engine:
    """How a run is spread.

    Attributes:
        name: ``local`` or ``ray``.
        address: a Ray cluster (``ray://host:10001``, ``host:6379`` or ``auto``); None: ``RAY_ADDRESS``, else a
            local Ray started for the run.
        workers: Ray model actors (embedding) and index shards (build); None: one per CPU of the cluster.
        gpus_per_worker: GPUs each model actor holds (0: CPU only; fractions share a GPU).
    """

    name: str = "local"
    address: str | None = None
    workers: int | None = None
    gpus_per_worker: float = 0.0

    def __post_init__(self) -> None:
        if self.name not in ENGINES:
            raise OptionError(f"--engine must be local or ray, got {self.name!r}")
        if self.workers is not None and self.workers < 1:
            raise OptionError(f"--workers must be >= 1 with --engine ray, got {self.workers}")
        if self.gpus_per_worker < 0:
            raise OptionError(f"--gpus-per-worker must be >= 0, got {self.gpus_per_worker:g}")
        if self.name == "local" and (self.address or self.gpus_per_worker):
            flag = "--ray-address" if self.address else "--gpus-per-worker"
            raise OptionError(f"{flag} needs --engine ray")

    @property
    def is_ray(self) -> bool:
        return self.name == "ray"

    def record(self, **extra: Any) -> dict[str, Any]:
        """What an artifact records of the engine that made it (``meta.json``'s ``engine``)."""
        return {"name": self.name, **extra}


def import_ray() -> Any:
    """The ``ray`` module, or a one-line error naming the extra."""
    try:
        import ray
        import ray.data  # noqa: F401
    except ImportError:
        raise PlacerecError(f"--engine ray needs Ray, an optional extra: {RAY_EXTRA} (or use --engine local)") from None
    return ray


@contextlib.contextmanager
def ray_session(engine: Engine) -> Iterator[Any]:
    """Ray connected for the block: an already initialised Ray is used as it is (and left running); else
    ``engine.address`` or ``RAY_ADDRESS``, else a local Ray for the run, stopped at the end."""
    ray = import_ray()
    if ray.is_initialized():
        _check_gpus(engine, ray, "the Ray this process is connected to")
        yield ray
        return
    address = engine.address or os.environ.get("RAY_ADDRESS") or None
    if address:
        _reachable(address, "--ray-address" if engine.address else "RAY_ADDRESS")
    try:
        if address:
            ray.init(address=address, log_to_driver=False, logging_level=logging.ERROR)
        else:
            ray.init(include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR)
    except Exception as e:  # ConnectionError, ValueError, RuntimeError ... all mean: no cluster there
        first = (str(e).strip().splitlines() or [type(e).__name__])[0][:160]
        where = f"--ray-address {address}" if engine.address else f"RAY_ADDRESS={address}" if address else "a local Ray"
        auth = "" if not address else (
            "; if the cluster uses token authentication (Ray's default for `ray start` since 2.59), run with "
            "RAY_AUTH_MODE=token and the cluster's token (~/.ray/auth_token, or RAY_AUTH_TOKEN)")
        raise PlacerecError(f"could not start or reach Ray at {where} ({first}){auth}; start a cluster with "
                            "`ray start --head` and pass its address, or leave --ray-address out for a local "
                            "one") from None
    res = ray.cluster_resources()
    log.info("ray: %s, %g CPU(s), %g GPU(s)", address or "local", res.get("CPU", 0), res.get("GPU", 0))
    try:
        _check_gpus(engine, ray, f"the Ray cluster ({address or 'local'})")
        yield ray
    finally:
        ray.shutdown()


def _check_gpus(engine: Engine, ray: Any, what: str) -> None:
    """Refuse ``--gpus-per-worker`` beyond the cluster's GPUs: its actors would wait for one forever."""
    gpus = ray.cluster_resources().get("GPU", 0)
    if engine.gpus_per_worker > gpus:
        raise PlacerecError(f"--gpus-per-worker {engine.gpus_per_worker:g}: {what} has {gpus:g} GPU(s); drop the "
                            "option, or add GPU nodes")


CONNECT_S = 5.0  # how long a cluster's port may take to answer before the address is called wrong


def _reachable(address: str, flag: str) -> None:
    """Refuse an address nothing listens at, at once (``ray.init`` retries a dead address for minutes)."""
    import socket

    if address == "auto":
        return
    host, _, port = address.split("://", 1)[-1].rpartition(":")
    try:
        with socket.create_connection((host or "127.0.0.1", int(port)), timeout=CONNECT_S) as sock:
            grpc = _speaks_grpc(sock)
    except ValueError:
        raise PlacerecError(f"{flag} {address}: not a Ray address; give host:port (e.g. 10.0.0.5:6379, what "
                            "`ray start --head` prints) or ray://host:10001") from None
    except OSError as e:
        raise PlacerecError(f"{flag} {address}: no Ray cluster answers there ({e.strerror or type(e).__name__}); "
                            "start one with `ray start --head` and pass the address it prints, or leave "
                            "--ray-address out for a local Ray") from None
    if not grpc:
        raise PlacerecError(f"{flag} {address}: something answers there, but not a Ray cluster (Ray's head speaks "
                            "gRPC on the port `ray start --head` prints, 6379 by default, or 10001 for ray://); "
                            "check the port")


def _speaks_grpc(sock: Any) -> bool:
    """Whether the server on ``sock`` answers HTTP/2's client preface with a SETTINGS frame, as every gRPC
    server (Ray's GCS and its client server) does; ``ray.init`` would wait on anything else for minutes."""
    sock.sendall(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00")
    head = b""
    try:
        while len(head) < 9:
            chunk = sock.recv(9 - len(head))
            if not chunk:
                break
            head += chunk
    except OSError:  # no answer within the timeout
        return False
    return len(head) == 9 and head[3] == 0x04  # frame type 4: SETTINGS


def session(engine: Engine) -> contextlib.AbstractContextManager[Any]:
    """:func:`ray_session` for ``--engine ray`` (one Ray for every step of a run), nothing for ``local``."""
    return ray_session(engine) if engine.is_ray else contextlib.nullcontext()


def cluster_workers(engine: Engine, ray: Any) -> int:
    """``engine.workers``, or one per CPU of the cluster (at least one)."""
    if engine.workers:
        return engine.workers
    return max(1, int(ray.cluster_resources().get("CPU", 1)))
