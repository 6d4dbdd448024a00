"""``TrainConfig`` and ``AugmentConfig``: the loop's and the augmentation's settings, JAX-free.

They live apart from ``jaxgest.training.steps`` and ``jaxgest.training.augment`` (which re-export them) so that the
CLI layer (``experiments.configs``) can name their defaults and choices without importing JAX:
``python -m experiments.train --help`` stays well under a second.
"""

from __future__ import annotations

import dataclasses
import math

from jaxgest.data.pipeline import CROPS  # noqa: F401 (how a sequence fills a row: a data choice)
from jaxgest.errors import UserError

OPTIMIZERS = ("sgd", "adam", "adamw")
SCHEDULES = ("plateau", "cosine", "step", "constant")
OPS = ("rotate", "scale", "shear", "translate", "jitter", "crop_resize", "joint_drop", "flip")
EVAL_CROPS = ("start", "uniform")  # and how evaluation cuts it: eval_crop


def eval_crop(crop: str) -> str:
    """The evaluation's crop of a run trained with ``crop``: ``uniform`` for uniform samplings, else ``start``."""
    return "uniform" if crop == "uniform" else "start"


def streaming_problem(crop: str | None) -> str | None:
    """Why a model trained with ``crop`` cannot label a live stream frame by frame, or None (the streaming
    loader, ``jaxgest.serving.load_recogniser``, refuses with it for a run and for an export)."""
    if eval_crop(crop or "start") == "uniform":
        return (
            "trained with --crop uniform, on every sequence resampled to its frames; a live stream sees each "
            "frame once, at its own rate; train the streaming model with --crop start"
        )
    return None


class AugmentError(UserError):
    """An augmentation that does not fit the streams (an unknown op; a spatial op on a stream of no points)."""


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """Which ops run (in ``OPS`` order) and their ranges; empty ``ops``: no augmentation."""

    ops: tuple[str, ...] = ()
    rotate: float = 0.3  # rad, uniform +- per axis
    scale: float = 0.1  # per axis, uniform 1 +- scale
    shear: float = 0.1
    translate: float = 0.1  # in the stream's units (body lengths after --scale)
    jitter: float = 0.01
    crop_min: float = 0.5  # shortest crop, as a fraction of the valid frames
    joint_drop: float = 0.05
    flip: float = 0.5  # probability
    # a 2D stream that is the projection of a 3D stream of the batch (x2d with x3d) gets the projection of that
    # stream's transform, one geometric transform per sample (jaxgest.training.augment); False: each stream draws
    # its own (the two then describe different poses: the ablation of docs/HALLUCINATION.md)
    paired: bool = True

    def __post_init__(self):
        unknown = [o for o in self.ops if o not in OPS]
        if unknown:
            raise AugmentError(f"unknown augmentation {unknown} (known: {', '.join(OPS)})")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation and loop settings (defaults: the Res-TCN recipe of docs/THESIS.md, the CLI's ``--recipe thesis``;
    a model's spec changes some, e.g. the LSTM's Adam 1e-3: ``TRAIN_DEFAULTS``)."""

    steps: int = 800
    batch_size: int = 64
    eval_batch_size: int = 0  # 0: same as batch_size
    frames: int = 300
    seed: int = 0
    optimizer: str = "sgd"  # sgd | adam | adamw (decoupled weight decay)
    learning_rate: float = 0.01
    momentum: float = 0.9
    nesterov: bool = True
    weight_decay: float = 0.0
    schedule: str = "plateau"  # plateau | cosine | step | constant: see steps.make_schedule
    warmup_steps: int = 0  # linear warmup from 0 (every schedule)
    final_lr_fraction: float = 0.0  # cosine: the last step's fraction of the learning rate
    decay_steps: tuple[int, ...] = ()  # step: the steps where the learning rate is multiplied by decay_factor
    decay_factor: float = 0.1
    clip_norm: float = 0.0  # clip the gradient to this global norm (0: off)
    plateau_factor: float = 0.1
    plateau_patience: int = 10  # evaluations without improvement of the validation loss
    plateau_patience_epochs: float = 0.0  # > 0: the patience in epochs instead (the loop converts it to evaluations)
    min_learning_rate: float = 1e-4
    eval_every: int = 200
    log_every: int = 50
    keep_checkpoints: int = 2
    crop: str = "random"  # sequences longer than `frames` in training: a random | start | center window, or uniform
    # (one frame of each of `frames` equal segments, data.frame_indices; evaluation then takes the segments' middles)
    test_clips: int = 1  # test time: scores averaged over this many uniformly placed windows (data.clip_start)
    freeze: tuple[str, ...] = ()  # parameter path prefixes that do not train, e.g. "net3d" or "net3d/unit0"
    data_parallel: bool = False  # shard batches over all devices of a jax.sharding Mesh
    augment: AugmentConfig = AugmentConfig()  # inside the train step (jaxgest.training.augment); no ops: none
    best_checkpoint: bool = True  # keep the state of the best validation accuracy too (WORKDIR/best/)
    # stop at an evaluation when neither the validation accuracy nor its loss improved for this many steps, and
    # end on the best-validation checkpoint (0: off; budget_rule's early_stop_patience gives the default's)
    early_stop_patience: int = 0
    # after training on the split less the carved validation (the selection run, WORKDIR/select/), train again
    # on the whole training split for the selection's step count, scaled to the same epochs (jaxgest.training.loop)
    refit: bool = False


# --------------------------------------------------------------------------- the budget rule (docs/RECIPES.md)

MIN_BATCH, MAX_BATCH = 16, 64  # the rule's batch: a power of two in between, at least STEPS_PER_EPOCH steps an epoch
STEPS_PER_EPOCH = 4
EPOCHS = 110  # the recipe's epochs where an epoch is many steps
MIN_STEPS = 1500  # the floor: a small set needs many epochs (an epoch of 60 clips is 4 steps)
WARMUP_FRACTION = 0.05  # of the budget: never most of it
PATIENCE_FRACTION, MIN_PATIENCE_EVALS = 0.2, 3  # early stop: no improvement for max(20% of the budget, 3 evaluations)
REFIT_BELOW = 1000  # refit by default below this many training clips (before carving: a validation under 200 clips)
# what the rule gives a budget flag that neither the command line nor the recipe sets (the CLI's --help states it)
RULE = {
    "steps": "max(--epochs x the clips / batch, --min_steps)",
    "batch_size": f"a power of two in [{MIN_BATCH}, {MAX_BATCH}] that leaves {STEPS_PER_EPOCH} steps an epoch",
    "warmup_steps": f"{WARMUP_FRACTION:.0%} of the steps",
    "early_stop_patience": f"max({PATIENCE_FRACTION:.0%} of the steps, {MIN_PATIENCE_EVALS} evaluations) with a "
    "validation that is not the test split",
}


@dataclasses.dataclass(frozen=True)
class Budget:
    """What the rule gave, from what: the batch, steps, warmup and early-stop patience of a run
    (run.json ``budget``)."""

    train_samples: int  # the clips the steps go over (the training split less the carved validation)
    batch_size: int
    steps_per_epoch: int
    epochs: float | None  # None: --steps given
    min_steps: int  # the floor (0: none)
    steps: int
    warmup_steps: int
    early_stop_patience: int  # steps (0: off)
    given: tuple[str, ...]  # the flags that replaced the rule's values
    why: str  # one line: budget: 1,500 steps = max(110 epochs x 3 steps, floor 1,500); batch 16; warmup 75


def rule_batch(train_samples: int) -> int:
    """The largest power of two that leaves ``STEPS_PER_EPOCH`` steps an epoch, within [MIN_BATCH, MAX_BATCH]."""
    b = 2 ** max(0, math.floor(math.log2(max(1, train_samples) / STEPS_PER_EPOCH)))
    return int(min(MAX_BATCH, max(MIN_BATCH, b)))


def budget_rule(
    train_samples: int,
    *,
    epochs: float | None = EPOCHS,
    min_steps: int = MIN_STEPS,
    steps: int | None = None,
    batch_size: int | None = None,
    warmup_steps: int | None = None,
    eval_every: int = TrainConfig.eval_every,
    early_stop: bool = True,
) -> Budget:
    """The default budget of ``train_samples`` clips; a value given (not None) wins over the rule's.

    batch: a power of two in [16, 64] with at least 4 steps an epoch; steps: max(epochs x steps an
    epoch, the floor) (``steps`` given: exactly that); warmup: 5% of the steps; early stop: after
    max(20% of the steps, 3 evaluations) without improvement of the validation accuracy or loss.
    """
    bs = batch_size if batch_size is not None else rule_batch(train_samples)
    per_epoch = max(1, math.ceil(train_samples / bs))
    if steps is not None:
        total, why = steps, f"{steps:,} steps (given)"
    else:
        by_epochs = max(1, math.ceil((epochs or 0) * train_samples / bs))
        total = max(by_epochs, min_steps)
        why = (
            f"{total:,} steps = max({epochs:g} epochs x {train_samples:,} clips / batch {bs} = {by_epochs:,}, "
            f"floor {min_steps:,})"
        )
    warm = warmup_steps if warmup_steps is not None else round(WARMUP_FRACTION * total)
    patience = max(math.ceil(PATIENCE_FRACTION * total), MIN_PATIENCE_EVALS * eval_every) if early_stop else 0
    given = tuple(
        n for n, v in (("steps", steps), ("batch_size", batch_size), ("warmup_steps", warmup_steps)) if v is not None
    )
    line = f"budget: {why}; batch {bs}; warmup {warm:,}; " + (
        f"early stop after {patience:,} steps" if patience else "no early stop"
    )
    return Budget(
        train_samples,
        bs,
        per_epoch,
        None if steps is not None else epochs,
        0 if steps is not None else min_steps,
        total,
        warm,
        patience,
        given,
        line,
    )
