"""The optimizer: gradient-norm clipping, then AdamW, with a one-cycle learning rate.

Paper / released defaults (reference notes, section 8): AdamW (lr 3e-4, weight decay 1e-3,
PyTorch's betas (0.9, 0.999) and eps 1e-8, decay on every parameter), the gradient's global
L2 norm clipped to 0.1 before AdamW, and PyTorch's ``OneCycleLR`` stepped once per
iteration: 30% cosine warm-up from ``lr / div_factor`` to ``lr``, then cosine annealing to
``lr / div_factor / final_div_factor`` (PyTorch's definition: ``final_div_factor`` divides
the *initial* lr, so the defaults 25 and 1e4 end at lr / 2.5e5).

The learning rate is a function of the iteration counter (``TrainState.step``), not of the
number of applied updates: the train step writes ``schedule(step)`` into the optimizer
state (`with_learning_rate`) before each update, so a step skipped by the non-finite guard
still moves the schedule on, like the data order, and resuming at step k gives the same lr.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import optax

SCHEDULES = ("one_cycle", "constant")


def _cos_anneal(start, end, pct):
    # end + (start - end) (1 + cos(pi pct)) / 2, written with cos^2(pi pct / 2) = (1 + cos(pi pct)) / 2,
    # which keeps float32 relative accuracy near pct = 1 (where the lr is tiny).
    return end + (start - end) * jnp.cos(0.5 * math.pi * pct) ** 2


def one_cycle_schedule(
    peak_lr: float,
    total_steps: int,
    *,
    warmup_fraction: float = 0.3,
    div_factor: float = 25.0,
    final_div_factor: float = 1e4,
):
    """PyTorch ``OneCycleLR`` (cosine, two phases) as a function of the iteration (0-based).

    With ``T = total_steps``, ``a = lr / div_factor``, ``z = a / final_div_factor`` and
    ``e = warmup_fraction * T - 1`` (a float, as in PyTorch):
    ``lr(t) = cos_anneal(a, lr, t / e)`` for ``t <= e``, else
    ``cos_anneal(lr, z, (t - e) / (T - 1 - e))``, with
    ``cos_anneal(s, f, p) = f + (s - f) (1 + cos(pi p)) / 2``. Steps past ``T - 1`` hold ``z``.

    Raises:
      ValueError: ``total_steps < 1``, a warm-up fraction outside [0, 1), or factors <= 0.
    """
    if total_steps < 1:
        raise ValueError(f"one_cycle_schedule: total_steps must be >= 1, found {total_steps}")
    if not 0.0 <= warmup_fraction < 1.0:
        raise ValueError(f"one_cycle_schedule: warmup_fraction must lie in [0, 1), found {warmup_fraction}")
    if div_factor <= 0 or final_div_factor <= 0:
        raise ValueError(
            f"one_cycle_schedule: div_factor and final_div_factor must be > 0, found "
            f"{div_factor}, {final_div_factor}"
        )
    initial = peak_lr / div_factor
    final = initial / final_div_factor
    up_end = float(warmup_fraction * total_steps) - 1.0
    down_end = float(total_steps - 1)

    def schedule(step):
        t = jnp.minimum(jnp.asarray(step, jnp.float32), down_end)
        warm = _cos_anneal(initial, peak_lr, t / up_end) if up_end > 0 else peak_lr
        span = down_end - up_end
        pct = jnp.clip((t - up_end) / span, 0.0, 1.0) if span > 0 else 1.0
        return jnp.where(t <= up_end, warm, _cos_anneal(peak_lr, final, pct))

    return schedule


def make_schedule(optim_config, total_steps: int):
    """The learning-rate schedule of ``config.optim`` over ``total_steps`` iterations."""
    kind = optim_config.schedule
    if kind == "one_cycle":
        return one_cycle_schedule(
            optim_config.lr,
            total_steps,
            warmup_fraction=optim_config.warmup_fraction,
            div_factor=optim_config.div_factor,
            final_div_factor=optim_config.final_div_factor,
        )
    if kind == "constant":
        lr = float(optim_config.lr)
        return lambda step: jnp.full((), lr, jnp.float32)
    raise ValueError(f"config.optim.schedule must be one of {SCHEDULES}, found {kind!r}")


def _clipped_adamw(learning_rate, weight_decay, b1, b2, eps, grad_clip_norm):
    return optax.chain(
        optax.clip_by_global_norm(grad_clip_norm),
        optax.adamw(learning_rate, b1=b1, b2=b2, eps=eps, weight_decay=weight_decay),
    )


def make_optimizer(optim_config) -> optax.GradientTransformation:
    """Clip-by-global-norm + AdamW with the learning rate as an injected hyperparameter.

    The initial learning rate in the state is ``config.optim.lr``; the train step replaces
    it with ``schedule(step)`` (`with_learning_rate`). ``grad_clip_norm <= 0`` disables
    clipping (an infinite norm bound).
    """
    clip = float(optim_config.grad_clip_norm)
    return optax.inject_hyperparams(_clipped_adamw)(
        learning_rate=float(optim_config.lr),
        weight_decay=float(optim_config.weight_decay),
        b1=float(optim_config.b1),
        b2=float(optim_config.b2),
        eps=float(optim_config.eps),
        grad_clip_norm=clip if clip > 0 else math.inf,
    )


def with_learning_rate(opt_state, learning_rate):
    """``opt_state`` of `make_optimizer` with its learning rate replaced (jit-able)."""
    hyper = dict(opt_state.hyperparams)
    hyper["learning_rate"] = jnp.asarray(learning_rate, hyper["learning_rate"].dtype)
    return opt_state._replace(hyperparams=hyper)

