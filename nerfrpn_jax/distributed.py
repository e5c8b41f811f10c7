"""Multi-process (multi-host) set-up through ``jax.distributed.initialize``.

Settings come from command-line flags first, then from the environment:

=====================  ===========================  ======================================
setting                flag                         environment
=====================  ===========================  ======================================
coordinator address    ``--coordinator-address``    ``JAX_COORDINATOR_ADDRESS`` (host:port)
number of processes    ``--num-processes``          ``JAX_NUM_PROCESSES``
this process's id      ``--process-id``             ``JAX_PROCESS_ID``
local device ids       ``--local-device-ids``       ``JAX_LOCAL_DEVICE_IDS`` (e.g. ``0,1``)
=====================  ===========================  ======================================

With more than one process, all of address, count and id are required and automatic cluster
detection is switched off (``cluster_detection_method="deactivate"``), so the same command
works on CPUs (gloo collectives, jax's default on the CPU backend), GPUs and TPUs.
``--cluster-detection auto`` instead lets jax detect Slurm, Open MPI, Kubernetes or Cloud
TPU and fill in what is unset. One process with nothing set initialises nothing.

``initialize`` must run before anything touches a jax device. `add_flags` adds the flags
above to a command's parser and `settings_from_args` resolves them (``nerfrpn train`` and
``nerfrpn nerf fit-many`` share them). `barrier` is where processes that work apart (``data
build``'s stages, ``nerf fit-many``'s shares) wait for each other.

Imports nothing from the package (jax and orbax only inside functions): every layer may use it.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
from collections.abc import Mapping

ENV_COORDINATOR = "JAX_COORDINATOR_ADDRESS"
ENV_NUM_PROCESSES = "JAX_NUM_PROCESSES"
ENV_PROCESS_ID = "JAX_PROCESS_ID"
ENV_LOCAL_DEVICE_IDS = "JAX_LOCAL_DEVICE_IDS"
# The wait `barrier` asks the coordination service for: longer than any stage one process runs
# alone (rendering and fitting thousands of rooms).
BARRIER_TIMEOUT_S = 72 * 3600
_barrier_calls = itertools.count()


@dataclasses.dataclass(frozen=True)
class DistributedSettings:
    """Resolved multi-process settings (None: not set)."""

    coordinator_address: str | None = None
    num_processes: int | None = None
    process_id: int | None = None
    local_device_ids: tuple[int, ...] | None = None
    cluster_detection: bool = False

    @property
    def multi_process(self) -> bool:
        return self.cluster_detection or (self.num_processes or 1) > 1


def _int(value, name: str) -> int | None:
    if value is None or value == "":
        return None
    try:
        return int(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an integer, found {value!r}") from None


def _ids(value, name: str) -> tuple[int, ...] | None:
    if value is None or value == "":
        return None
    if isinstance(value, str):
        parts = [p.strip() for p in value.split(",") if p.strip()]
    else:
        parts = list(value)
    try:
        return tuple(int(p) for p in parts)
    except ValueError:
        raise ValueError(f"{name} must be comma-separated integers, found {value!r}") from None


def resolve_settings(
    *,
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    local_device_ids=None,
    cluster_detection: str = "none",
    environ: Mapping[str, str] | None = None,
) -> DistributedSettings:
    """Flags (the arguments) over environment variables (module docstring).

    Raises:
      ValueError: malformed numbers, an unknown ``cluster_detection``, or an incomplete or
        inconsistent multi-process setting (naming the missing flag and variable).
    """
    env = os.environ if environ is None else environ
    if cluster_detection not in ("none", "auto"):
        raise ValueError(f"--cluster-detection must be 'none' or 'auto', found {cluster_detection!r}")
    settings = DistributedSettings(
        coordinator_address=coordinator_address or env.get(ENV_COORDINATOR) or None,
        num_processes=_int(num_processes if num_processes is not None else env.get(ENV_NUM_PROCESSES),
                           "--num-processes / " + ENV_NUM_PROCESSES),
        process_id=_int(process_id if process_id is not None else env.get(ENV_PROCESS_ID),
                        "--process-id / " + ENV_PROCESS_ID),
        local_device_ids=_ids(
            local_device_ids if local_device_ids is not None else env.get(ENV_LOCAL_DEVICE_IDS),
            "--local-device-ids / " + ENV_LOCAL_DEVICE_IDS),
        cluster_detection=cluster_detection == "auto",
    )
    if settings.cluster_detection:
        return settings
    n = settings.num_processes
    if n is not None and n < 1:
        raise ValueError(f"--num-processes / {ENV_NUM_PROCESSES} must be >= 1, found {n}")
    if (n or 1) > 1:
        missing = [
            f"{flag} / {var}"
            for flag, var, value in (
                ("--coordinator-address", ENV_COORDINATOR, settings.coordinator_address),
                ("--process-id", ENV_PROCESS_ID, settings.process_id),
            )
            if value is None
        ]
        if missing:
            raise ValueError(f"{n} processes need {' and '.join(missing)}")
        if not 0 <= settings.process_id < n:
            raise ValueError(f"process id {settings.process_id} must lie in [0, {n}) for {n} processes")
    elif settings.process_id not in (None, 0):
        raise ValueError(f"process id {settings.process_id} given for a single process (set --num-processes)")
    return settings


def add_flags(parser) -> None:
    """Adds the multi-process flags (module docstring) to an argparse parser, as a group."""
    dist = parser.add_argument_group("multi-process (defaults from JAX_COORDINATOR_ADDRESS, "
                                     "JAX_NUM_PROCESSES, JAX_PROCESS_ID, JAX_LOCAL_DEVICE_IDS)")
    dist.add_argument("--coordinator-address", default=None, metavar="HOST:PORT",
                      help="process 0's address and a free port")
    dist.add_argument("--num-processes", type=int, default=None, help="number of processes")
    dist.add_argument("--process-id", type=int, default=None, help="this process's id in [0, N)")
    dist.add_argument("--local-device-ids", default=None, metavar="IDS",
                      help="comma-separated local device ids")
    dist.add_argument("--cluster-detection", choices=("none", "auto"), default="none",
                      help="'auto': let jax detect Slurm / Open MPI / TPU / Kubernetes settings")


def settings_from_args(args, environ: Mapping[str, str] | None = None) -> DistributedSettings:
    """`resolve_settings` of the flags `add_flags` added (ValueError as there)."""
    return resolve_settings(
        coordinator_address=args.coordinator_address, num_processes=args.num_processes,
        process_id=args.process_id, local_device_ids=args.local_device_ids,
        cluster_detection=args.cluster_detection, environ=environ,
    )


def initialize(settings: DistributedSettings, *, timeout_s: int = 300) -> bool:
    """Calls ``jax.distributed.initialize`` for a multi-process setting; returns whether it did.

    Must run before any jax computation or device query in this process.
    """
    if not settings.multi_process:
        return False
    import jax

    if settings.cluster_detection:
        jax.distributed.initialize(
            coordinator_address=settings.coordinator_address,
            num_processes=settings.num_processes,
            process_id=settings.process_id,
            local_device_ids=list(settings.local_device_ids) if settings.local_device_ids else None,
            initialization_timeout=timeout_s,
        )
    else:
        jax.distributed.initialize(
            coordinator_address=settings.coordinator_address,
            num_processes=settings.num_processes,
            process_id=settings.process_id,
            local_device_ids=list(settings.local_device_ids) if settings.local_device_ids else None,
            cluster_detection_method="deactivate",
            initialization_timeout=timeout_s,
        )
    return True


def barrier(name: str) -> None:
    """Waits until every process has called ``barrier`` with this name (no-op for one process).

    The coordination service's barrier (orbax's `get_barrier_sync_fn`, on the client that
    ``jax.distributed.initialize`` started; `BARRIER_TIMEOUT_S` asked for), not a device
    collective: the first collective of a run sets up the CPU collectives with a fixed 30 s
    deadline, so a process that reached ``sync_global_devices`` more than 30 s before the
    others failed (``data build``: they wait while process 0 renders the rooms). Every process
    must meet the same barriers in the same order; the n-th call's key is ``name#n``, so a
    name may repeat.
    """
    import jax

    index = next(_barrier_calls)
    if jax.process_count() == 1:
        return
    from orbax.checkpoint import multihost

    multihost.get_barrier_sync_fn()(key=f"{name}#{index}", timeout_ms=BARRIER_TIMEOUT_S * 1000)
