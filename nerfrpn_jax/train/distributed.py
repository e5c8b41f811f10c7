"""Multi-process set-up of `nerfrpn train`: lives in `nerfrpn_jax.distributed` (shared with
``nerfrpn nerf fit-many``, below both nerf and train); re-exported here."""

from nerfrpn_jax.distributed import (  # noqa: F401
    ENV_COORDINATOR,
    ENV_LOCAL_DEVICE_IDS,
    ENV_NUM_PROCESSES,
    ENV_PROCESS_ID,
    DistributedSettings,
    add_flags,
    initialize,
    resolve_settings,
    settings_from_args,
)
