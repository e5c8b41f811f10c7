"""A toy `TrainableModel` for testing the training machinery independently of the detector.

Conv 3^3 -> BatchNorm (synchronised over the pmap axis when one is given) -> ReLU -> global
mean -> Dense(1) per scene, trained by regression onto a function of the scene's (augmented)
boxes. Its loss is a mean over scenes, so the mean over devices of the per-device losses is
exactly the loss of the global batch (the `TrainableModel` contract), and with the
synchronised batch norm one device and several devices must give the same update.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from nerfrpn_jax.train.state import TrainableModel


class ToyNet(nn.Module):
    axis_name: str | None = None

    @nn.compact
    def __call__(self, grid, train: bool):
        # no conv bias: BN follows, so its gradient would be zero (and Adam would amplify the noise)
        x = nn.Conv(4, (3, 3, 3), use_bias=False, name="conv")(grid)
        x = nn.BatchNorm(use_running_average=not train, momentum=0.9, axis_name=self.axis_name, name="bn")(x)
        x = nn.relu(x)
        return nn.Dense(1, name="out")(jnp.mean(x, axis=(1, 2, 3)))[:, 0]


def _target(batch):
    """Per scene: mean box centre x (voxels) / 32 over real boxes (moves with augmentation)."""
    m = batch["box_mask"].astype(jnp.float32)
    return jnp.sum(batch["boxes"][..., 0] * m, axis=1) / jnp.maximum(jnp.sum(m, axis=1), 1.0) / 32.0


def toy_trainable() -> TrainableModel:
    def init(key, batch):
        variables = ToyNet().init(key, batch["grid"], train=False)
        return variables["params"], {"batch_stats": variables["batch_stats"]}

    def loss(params, model_state, batch, key, axis_name):
        out, new_state = ToyNet(axis_name).apply(
            {"params": params, **model_state}, batch["grid"], train=True, mutable=["batch_stats"])
        value = jnp.mean((out - _target(batch)) ** 2)
        return value, ({"mse": value}, dict(new_state))

    def predict(params, model_state, batch):
        out = ToyNet().apply({"params": params, **model_state}, batch["grid"], train=False)
        sizes = batch["sizes"].astype(jnp.float32)
        centre = sizes / 2
        extent = sizes / 2 * jax.nn.sigmoid(out)[:, None]
        boxes = jnp.concatenate([centre, extent, jnp.zeros_like(out)[:, None]], axis=-1)[:, None, :]
        scores = jax.nn.sigmoid(out)[:, None]
        return {"boxes": boxes, "scores": scores, "valid": jnp.ones(boxes.shape[:2], bool)}

    return TrainableModel(init=init, loss=loss, predict=predict, description="toy conv-BN regressor")
