"""Training: configs, input pipeline, optimizer, pmapped train step, checkpoints, the loop.

Modules: `config_utils` (config files and ``--config.KEY=VALUE`` overrides), `presets`
(the config schema, `check_config` and the named dataset presets; the values are in
configs/*.py), `input_pipeline` (seeded data order, padding,
device sharding), `optim` (clipped AdamW + one-cycle), `state` (TrainState, the model
interface), `model` (a detector from the config as a `TrainableModel`), `step` (jit/pmap
train step with the non-finite guard), `checkpoint` (the checkpoint format: orbax latest +
best, written, found and read), `trained_model` (a trained detector read back for inference
or a warm start, the shipped model), `distributed` (jax.distributed set-up), `loop` (`train`),
`cli` (`nerfrpn train`). Import the submodule
you need; this package imports nothing heavy.
"""
