"""Subprocess entry point of the multi-device and multi-process training tests.

  python train_worker.py devices --root DATA --out DIR
      (run with XLA_FLAGS=--xla_force_host_platform_device_count=2) trains the toy model on the
      same global batches on 1 and on 2 local devices, writes DIR/devices_{1,2}.npz.
  python train_worker.py process --root DATA --out DIR --process-id I --num-processes N --port P
      one of N processes on 127.0.0.1 (CPU collectives), 1 local device each; writes
      DIR/process_I.npz.
  python train_worker.py train --root DATA --out DIR [--resume] [--steps N]
      trains the toy model in DIR (checkpoints every 2 steps, one-cycle schedule, augmentation)
      and writes DIR/final.npz; the resume test kills it with SIGKILL and starts it again.

Each .npz holds the flattened final parameters and batch-norm statistics (keys = paths) and
``step``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def flat_variables(state) -> dict:
    """{"params/...": array, "model_state/...": array} of a host TrainState."""
    import jax
    import numpy as np

    flat = {}
    for prefix, tree in (("params", state.params), ("model_state", state.model_state)):
        for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
            flat[prefix + "/" + "/".join(str(getattr(k, "key", k)) for k in path)] = np.asarray(leaf)
    return flat


def toy_config(root: str, num_steps: int = 3):
    from conftest import tiny_config

    return tiny_config(Path(root), **{"train.num_steps": num_steps, "train.checkpoint_every_steps": 0,
                                      "augment.p_rot90": 0.5, "optim.schedule": "constant", "optim.lr": 0.05})


def run_devices(args) -> None:
    import jax
    import numpy as np

    from nerfrpn_jax.train.loop import train
    from train_toy import toy_trainable

    devices = jax.local_devices()
    assert len(devices) >= 2, f"needs 2 forced host devices, found {devices}"
    for n in (1, 2):
        result = train(toy_config(args.root), Path(args.out) / f"run_{n}", model=toy_trainable(),
                       devices=devices[:n], progress=False)
        np.savez(Path(args.out) / f"devices_{n}.npz", step=result.step, **flat_variables(result.state))


def run_process(args) -> None:
    from nerfrpn_jax import distributed

    settings = distributed.resolve_settings(
        coordinator_address=f"127.0.0.1:{args.port}", num_processes=args.num_processes,
        process_id=args.process_id)
    distributed.initialize(settings, timeout_s=120)
    import jax
    import numpy as np

    from nerfrpn_jax.train.loop import train
    from train_toy import toy_trainable

    assert jax.process_count() == args.num_processes and jax.process_index() == args.process_id
    result = train(toy_config(args.root), Path(args.out) / "run", model=toy_trainable(), progress=False)
    np.savez(Path(args.out) / f"process_{args.process_id}.npz", step=result.step,
             devices=jax.device_count(), **flat_variables(result.state))


def run_train(args) -> None:
    import numpy as np

    from conftest import tiny_config
    from nerfrpn_jax.train.loop import train
    from train_toy import toy_trainable

    config = tiny_config(Path(args.root), **{"train.num_steps": args.steps, "train.checkpoint_every_steps": 2,
                                             "data.prefetch": 2})
    result = train(config, Path(args.out), resume=args.resume, model=toy_trainable(), progress=False)
    np.savez(Path(args.out) / "final.npz", step=result.step, **flat_variables(result.state))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("mode", choices=("devices", "process", "train"))
    parser.add_argument("--root", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--process-id", type=int, default=0)
    parser.add_argument("--num-processes", type=int, default=1)
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--resume", action="store_true")
    args = parser.parse_args()
    Path(args.out).mkdir(parents=True, exist_ok=True)
    {"devices": run_devices, "process": run_process, "train": run_train}[args.mode](args)


if __name__ == "__main__":
    main()
