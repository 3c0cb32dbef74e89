"""Ray for ``scrimp-eval --ray`` and ``scrimp-train --ray``: join a cluster, size it, map work over actors.

    from scrimp_runtime.distributed import ActorPool, actor_count, connect, remote_class

    with connect(address):                 # None, "local": a local instance; "auto", HOST:PORT, ray://HOST:PORT: a cluster
        Worker = remote_class(RolloutWorker)   # one CPU per actor; Ray does not restart it, the pool replaces it
        with ActorPool(lambda: Worker.remote(config), actor_count(None), on_replace=log) as pool:
            for result in pool.map("rollout", shares, weights_ref):  # in the order of ``shares``
                ...

Results come in the order of the items whatever actor computed them, so work whose randomness is
keyed by the item (``world.keyed_random``) gives the same results as a loop in one process. An actor
whose process dies while working on an item (``ray.exceptions.RayActorError``: killed, out of memory,
its node lost) is replaced by a new one from ``make_actor`` and the item runs again;
``on_replace(index, error)`` is told first, so the caller's log can say so. An item whose actor died
``attempts`` times in all, or an actor that cannot start (its ``__init__`` raised), stops the map with a
``ScrimpError``; an exception raised by the method itself is re-raised as it is (Ray does not retry it).

Ray is imported lazily (the extra ``scrimp[ray]``): without it every function here raises a
``ScrimpError`` that says how to install it. Actors unpickle their arguments and import the project's
modules on their node, so on a real cluster every node needs the project installed, and every path an
actor opens (a model package) at the same place.
"""

from __future__ import annotations

import socket
from collections import deque
from contextlib import contextmanager
from typing import Callable, Iterable, Iterator

from .errors import ScrimpError

INSTALL_HINT = "pip install 'scrimp[ray]' (or scripts/setup.sh ...,ray)"
ADDRESSES = "local, auto, HOST:PORT or ray://HOST:PORT"
CONNECT_TIMEOUT = 5.0  # seconds to wait for a cluster's port to answer (Ray itself retries for minutes)


def import_ray():
    """The ``ray`` module, or a ``ScrimpError`` saying how to install it."""
    try:
        import ray
    except ImportError:
        raise ScrimpError(f"Ray is not installed: {INSTALL_HINT}") from None
    return ray


def _check_reachable(address: str) -> None:
    """Refuse a malformed address, or one where nothing answers, before ``ray.init`` waits on it for minutes."""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise ScrimpError(f"a Ray address is {ADDRESSES}; got {address!r}")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT).close()
    except OSError as error:
        raise ScrimpError(f"no Ray cluster answers at {address!r}: {error}") from None


@contextmanager
def connect(address: str | None = None, *, num_cpus: int | None = None):
    """Ray, connected for the ``with`` block; yields the ``ray`` module.

    ``address`` None or "local" starts a local instance with ``num_cpus`` CPUs (default: the machine's);
    "auto" joins the cluster this machine belongs to, "HOST:PORT" (the head's GCS address, ``ray start
    --head`` prints it) or "ray://HOST:PORT" (Ray Client) that cluster, and ``num_cpus`` is ignored: a
    cluster has its own. On exit Ray is shut down if this call started or joined it; where Ray is already
    initialised, ``connect`` uses that connection, whatever ``address`` says, and leaves it open (it
    nests). A malformed address, or one where nothing answers, is refused either way.
    """
    ray = import_ray()
    if address not in (None, "local", "auto"):
        _check_reachable(address)
    if ray.is_initialized():
        yield ray
        return
    options = {"include_dashboard": False, "log_to_driver": False}
    if address in (None, "local"):
        options |= {"address": "local", "num_cpus": num_cpus}
    else:
        options["address"] = address
    try:
        ray.init(**options)
    except (ConnectionError, ValueError, RuntimeError) as error:
        raise ScrimpError(f"cannot connect to Ray at {address!r}: {error}") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def _connected():
    ray = import_ray()
    if not ray.is_initialized():
        raise ScrimpError("Ray is not connected: call this inside `with distributed.connect(...)`")
    return ray


def cluster_cpus() -> int:
    """The CPUs of the connected cluster, all nodes together (busy ones included)."""
    return int(_connected().cluster_resources().get("CPU", 0))


def cluster_nodes() -> int:
    """The live nodes of the connected cluster."""
    return sum(1 for node in _connected().nodes() if node.get("Alive"))


def actor_count(requested: int | None, num_cpus: float = 1) -> int:
    """How many actors of ``num_cpus`` CPUs each to start: ``requested``, or as many as the cluster holds.

    More than the cluster holds is refused: the ones beyond would wait for a CPU forever, and their items with them.
    """
    fits = int(cluster_cpus() // num_cpus)
    if requested is None:
        if fits < 1:
            raise ScrimpError(f"the Ray cluster has {cluster_cpus()} CPUs: not one actor of {num_cpus} CPUs fits")
        return fits
    if not 1 <= requested <= fits:
        raise ScrimpError(f"{requested} actors of {num_cpus} CPUs each: the Ray cluster holds 1 to {fits}")
    return requested


def remote_class(cls: type, num_cpus: float = 1):
    """``cls`` as a Ray actor class of ``num_cpus`` CPUs that Ray never restarts (``ActorPool`` replaces it)."""
    return import_ray().remote(num_cpus=num_cpus, max_restarts=0)(cls)


class FunctionActor:
    """A process pool's worker as an actor body: ``initializer(*initargs)`` once, then ``function(item)`` per ``run``.

    ``remote_class(FunctionActor).remote(initializer, initargs, function)``, the Ray twin of
    ``ProcessPoolExecutor(initializer=initializer, initargs=initargs)`` with ``map(function, items)``.
    """

    def __init__(self, initializer: Callable | None, initargs: tuple, function: Callable) -> None:
        if initializer is not None:
            initializer(*initargs)
        self.function = function

    def run(self, item):
        return self.function(item)


def _last_line(error: Exception) -> str:
    return next((line.strip() for line in reversed(str(error).splitlines()) if line.strip()), type(error).__name__)


class ActorPool:
    """``size`` actors made by ``make_actor()`` (a handle, for example ``Worker.remote(...)``), kept across maps.

    ``on_replace(index, error)`` is called when the actor working on item ``index`` died and was replaced;
    the item runs again (next in line, on the first free actor), up to ``attempts`` times in all. A replaced actor comes from
    ``make_actor()`` afresh: state that must outlive an actor goes into ``make_actor`` or the items.
    """

    def __init__(self, make_actor: Callable, size: int, *, on_replace: Callable[[int, Exception], None] | None = None,
                 attempts: int = 3) -> None:
        self.ray = _connected()
        if size < 1 or attempts < 1:
            raise ScrimpError(f"an actor pool needs size >= 1 and attempts >= 1, got {size} and {attempts}")
        self.make_actor, self.on_replace, self.attempts = make_actor, on_replace, attempts
        self.actors = [make_actor() for _ in range(size)]

    def map(self, method: str, items: Iterable, *shared) -> Iterator:
        """``actor.<method>(item, *shared)`` for every item, one item per actor at a time; yields the results in item order.

        ``shared`` goes to every call as it is (pass ``ray.put(big)``: Ray resolves an object reference
        given as an argument). Consume the iterator to the end before the next ``map``.
        """
        ray, items = self.ray, list(items)
        todo, free = deque(range(len(items))), deque(range(len(self.actors)))
        running: dict = {}  # object reference -> (actor slot, item index)
        finished: dict = {}
        tries = [0] * len(items)
        emitted = 0
        while emitted < len(items):
            while todo and free:
                slot, index = free.popleft(), todo.popleft()
                tries[index] += 1
                running[getattr(self.actors[slot], method).remote(items[index], *shared)] = (slot, index)
            (ref,), _ = ray.wait(list(running), num_returns=1)
            slot, index = running.pop(ref)
            try:
                finished[index] = ray.get(ref)
            except ray.exceptions.RayActorError as error:
                self._replace(slot, index, error, tries[index])
                todo.appendleft(index)
            except ray.exceptions.RayTaskError as error:  # the method raised: its own exception, not Ray's wrapper
                raise (error.cause if isinstance(error.cause, ScrimpError) else error) from None
            free.append(slot)
            while emitted in finished:
                yield finished.pop(emitted)
                emitted += 1

    def _replace(self, slot: int, index: int, error: Exception, tries: int) -> None:
        if getattr(error, "actor_init_failed", False):
            raise ScrimpError(f"a Ray actor could not start: {_last_line(error)}") from None
        if tries >= self.attempts:
            last = _last_line(error).split(". ")[0]
            raise ScrimpError(f"item {index}: its actor died {tries} times, the last time: {last}") from None
        self.ray.kill(self.actors[slot])  # (dead already, or unreachable: make sure)
        self.actors[slot] = self.make_actor()
        if self.on_replace is not None:
            self.on_replace(index, error)

    def close(self) -> None:
        for actor in self.actors:
            self.ray.kill(actor)
        self.actors = []

    def __enter__(self) -> ActorPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def ordered_map(make_actor: Callable, method: str, items: Iterable, num_actors: int, *shared,
                on_replace: Callable[[int, Exception], None] | None = None, attempts: int = 3) -> Iterator:
    """``ActorPool.map`` on a pool of ``min(num_actors, len(items))`` actors made for this map and killed after it."""
    items = list(items)
    if not items:
        return
    with ActorPool(make_actor, min(num_actors, len(items)), on_replace=on_replace, attempts=attempts) as pool:
        yield from pool.map(method, items, *shared)
