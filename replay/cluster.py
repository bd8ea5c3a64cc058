"""Ray for geonav's parallel work: an embedded local Ray or a cluster, and map tiles as tasks.

`start_ray` starts an embedded local Ray (one worker per core, each held to one thread:
``OMP_NUM_THREADS=1``; nothing to set up) or connects to the cluster at an address
(``ray://HOST:PORT`` through Ray Client, or a cluster's ``HOST:PORT``), whose nodes keep
their own environment. A cluster with Ray's token authentication needs
``RAY_AUTH_MODE=token`` and its token here too. `geonav study` runs its flights on it;
`RayTileEncoder` encodes a map's tiles on it (`geonav map train --workers N` or
``--address``), each task reading the map's folder and orthophoto, so on a cluster they
must be on a file system every node sees.
"""

from __future__ import annotations

import logging
import os
import socket
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from tqdm import tqdm

from geonav.errors import InputError
from geonav.map_encode import TILE_REFERENCES, encode_tile, tile_ranges
from geonav.refmap.store import ReferenceMap

logger = logging.getLogger(__name__)

CONNECT_TIMEOUT_S = 5.0
"""How long an address is given to answer before the command gives up."""
CLIENT_TRIES = 3
"""Connections tried when a Ray Client server answers but fails to start this client's."""
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
"""The embedded Ray's worker environment: the numeric libraries' thread pools held to one
thread, one core per task."""


def start_ray(address: str | None, workers: int, command: str) -> Any:
    """`ray`, initialised: embedded with `workers` CPUs (address None), or connected.

    Raises:
        InputError: No cluster answers at `address` (`command` names what needed it).
    """
    try:
        import ray
    except ImportError:  # pragma: no cover (a dependency)
        raise InputError(f"{command} needs ray (pip install 'ray[client]')") from None
    if address is not None:
        _check_listening(address)
    kwargs: dict[str, Any] = {
        "include_dashboard": False,
        "log_to_driver": False,
        "logging_level": logging.WARNING,
    }
    if address is None:  # a cluster's nodes keep their own environment
        kwargs["num_cpus"] = workers
        kwargs["runtime_env"] = {"env_vars": WORKER_ENV}
        # an embedded cluster on loopback: its token authentication needs no reminder
        logging.getLogger("ray._private.authentication.authentication_token_setup").setLevel(
            logging.ERROR
        )
    try:
        for attempt in range(CLIENT_TRIES):
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # Ray Client's own words on a timeout
                    # "local": a new instance even beside a cluster that `ray start` left on
                    # this machine (None would connect to that one)
                    ray.init(address=address or "local", **kwargs)
                break
            except (ConnectionError, RuntimeError) as exc:
                # the cluster answered, but the server it starts for this client did not
                if "Initialization failure from server" not in str(exc):
                    raise
                if attempt == CLIENT_TRIES - 1:
                    raise
                logger.warning("%s: its client server did not start; trying again", address)
                ray.shutdown()
                time.sleep(2.0)
    except (ConnectionError, TimeoutError, RuntimeError, ValueError) as exc:
        if address is None:
            raise InputError(
                f"{command}: could not start a local Ray ({' '.join(str(exc).split())})"
            ) from None
        hint = ""
        if str(address).startswith("ray://") and not os.environ.get("RAY_AUTH_MODE"):
            hint = "; a cluster with token authentication needs RAY_AUTH_MODE=token here too"
        raise InputError(
            f"--address {address}: no Ray cluster to connect to "
            f"({' '.join(str(exc).split())}{hint})"
        ) from None
    return ray


def _check_listening(address: str) -> None:
    """Refuse at once an address where nothing listens (Ray itself retries for minutes)."""
    hostport = address.removeprefix("ray://")
    host, sep, port = hostport.rpartition(":")
    if address == "auto" or not sep:
        return  # Ray's own lookup
    if not port.isdigit():
        raise InputError(f"--address {address}: expected ray://HOST:PORT or HOST:PORT")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT_S):
            pass
    except OSError as exc:
        raise InputError(
            f"--address {address}: no Ray cluster to connect to (nothing answers there: {exc})"
        ) from None


class RayTileEncoder:
    """Encodes a map's references tile by tile as Ray tasks (`geonav.map_encode.TileEncoder`).

    Each tile (`geonav.map_encode.tile_ranges`) is one task of one CPU that renders and
    encodes its references from the map folder and the encoder's bytes
    (`geonav.map_encode.encode_tile`); the codes come back in order, the same as one
    process's. A task that fails fails the encoding (nothing is stored).

    Args:
        workers: CPUs of the embedded Ray (ignored with `address`).
        address: A cluster (`start_ray`); None: an embedded Ray.
        tile: References a tile.
        progress: A progress bar over the tiles.
    """

    def __init__(
        self,
        workers: int = 2,
        address: str | None = None,
        tile: int = TILE_REFERENCES,
        progress: bool = False,
    ) -> None:
        tile_ranges(0, tile)  # refuses a bad tile size now
        self.workers, self.address, self.tile, self.progress = workers, address, tile, progress

    def __call__(self, refmap: ReferenceMap, encoder_file: Path) -> npt.NDArray[np.float32]:
        """The codes of every reference of `refmap`, (N, D) float32, in grid order."""
        ranges = tile_ranges(len(refmap), self.tile)
        ray = start_ray(self.address, self.workers, "geonav map train")
        try:
            task = ray.remote(num_cpus=1, max_retries=1)(encode_tile)
            enc = ray.put(Path(encoder_file).read_bytes())
            root = str(Path(refmap.root).resolve())
            refs = [task.remote(root, enc, Path(encoder_file).name, a, b) for a, b in ranges]
            index = {ref: k for k, ref in enumerate(refs)}
            parts: list[Any] = [None] * len(refs)
            with tqdm(total=len(refs), desc="tiles", unit="tile", disable=not self.progress) as bar:
                pending = list(refs)
                try:
                    while pending:
                        ready, pending = ray.wait(pending, num_returns=1)
                        for ref in ready:
                            parts[index[ref]] = ray.get(ref)
                            bar.update(1)
                except KeyboardInterrupt:
                    for ref in pending:
                        ray.cancel(ref, force=True)
                    raise
        except ray.exceptions.RayTaskError as exc:
            raise InputError(
                f"{refmap.root}: a tile failed to encode ({' '.join(str(exc).split())[:300]})"
            ) from None
        finally:
            ray.shutdown()
        return np.concatenate(parts).astype(np.float32, copy=False)
