"""Streaming recogniser: a trained LSTM run one frame at a time, and a command filter for robot control.

    rec = online.load_recogniser("runs/lstm")            # or Recogniser.create(config, params, normalizer)
    state = rec.init_state()
    for keypoints_50_3 in frames:                        # one OpenPose frame (50, 3), or any stream's frame
        state, probs_K = rec.step(state, rec.features(keypoints_50_3))
        command = command_filter.update(np.asarray(probs_K))   # a class name, or None ("none")

The command filter, ``FilterConfig`` and ``PersonTracker`` live in ``jaxgest.serving.command_filter`` (numpy only, so
the exported recogniser of ``jaxgest.serving.onnx_runtime`` uses them without JAX) and are importable from here.

``step`` is one jitted program whose carry (``(layers, 2, hidden)`` float32) is donated, so
the steady state allocates no new device buffers and never recompiles. The feature
normalisation is the training run's (WORKDIR/run.json "normalizers"), applied inside the
step with the same float32 arithmetic as ``jaxgest.data.pipeline.Normalizer``; ``features`` applies
the stream's per-frame feature function first (``skeleton.openpose_features`` for
``openpose``; ``runtime.frame_features``), exactly as ``jaxgest.data.pipeline.load_split`` does for
training. A run normalised per whole sample (``--center sample``, ``--body_rotate``,
``--body_scale`` on a non-openpose stream) cannot stream and is refused; ``--center frame``
(each frame on its own root joint) streams exactly. The per-frame
outputs equal the full-sequence model's (tests/test_online.py).

Latency: call ``jaxgest.devices.cpu.synchronous_dispatch()`` before the first JAX computation of a live
process. JAX's default CPU dispatch hands every call to a worker thread; on a busy machine
that handoff, not the arithmetic, decides the tail (p99 1-4 ms instead of < 0.1 ms).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxgest.runs import checkpoint
from jaxgest.devices import cpu
from jaxgest.serving import onnx_runtime as runtime
from jaxgest.data import pipeline as data_lib
from jaxgest.serving.command_filter import CommandFilter, FilterConfig, PersonTracker, filter_stream, latency_summary
from jaxgest.errors import UserError
from jaxgest.models import lstm
from jaxgest.training.config import streaming_problem

__all__ = ["CommandFilter", "FilterConfig", "PersonTracker", "Recogniser", "RunError", "filter_stream", "latency_summary",
           "load_recogniser"]


class RunError(UserError):
    """A workdir that cannot drive the streaming recogniser (names the file and the problem)."""


@dataclasses.dataclass(frozen=True)
class Recogniser:
    """A trained LSTM as a per-frame function ``step(state, features_F) -> (state, probs_K)``."""

    config: lstm.LSTMConfig
    classes: tuple[str, ...]
    stream: str
    num_features: int
    step: Callable[[jax.Array, Any], tuple[jax.Array, jax.Array]]
    feature_fn: Callable[[np.ndarray], np.ndarray]

    @staticmethod
    def create(
        config: lstm.LSTMConfig,
        params: Any,
        normalizer: data_lib.Normalizer,
        *,
        classes: Sequence[str] | None = None,
        stream: str = "openpose",
        spatial: dict[str, Any] | None = None,
        modality: dict[str, Any] | None = None,
    ) -> "Recogniser":
        """Jit the one-frame step for these parameters and this training normaliser; ``spatial``: the run's
        spatial normalisation (``runtime.input_specs``), which a stream applies only per frame (``--center frame``)."""
        runtime.check_streamable(spatial, f"stream {stream!r}", modality)
        model = lstm.LSTM(config)
        params = jax.tree_util.tree_map(jnp.asarray, params)
        mean_F, std_F = jnp.asarray(normalizer.mean_F, jnp.float32), jnp.asarray(normalizer.std_F, jnp.float32)
        layers = config.layers

        def step(carry_L2H: jax.Array, x_F: jax.Array) -> tuple[jax.Array, jax.Array]:
            x_1F = ((jnp.asarray(x_F, jnp.float32) - mean_F) / std_F)[None]
            carry = tuple((carry_L2H[l, 0][None], carry_L2H[l, 1][None]) for l in range(layers))
            carry, logits_1K = model.apply({"params": params}, carry, x_1F, method="step")
            new_L2H = jnp.stack([jnp.stack([h[0], c[0]]) for h, c in carry])
            return new_L2H, jax.nn.softmax(logits_1K[0])

        classes = tuple(classes) if classes is not None else tuple(f"class{k}" for k in range(config.num_classes))
        if len(classes) != config.num_classes:
            raise UserError(f"{len(classes)} class names for a {config.num_classes}-class model")
        return Recogniser(
            config=config,
            classes=classes,
            stream=stream,
            num_features=int(mean_F.shape[0]),
            step=cpu.jit(step, donate_argnums=0),
            feature_fn=lambda frame: runtime.frame_features(frame, stream, spatial, modality),
        )

    def init_state(self) -> jax.Array:
        """The all-zero carry of a new stream, (layers, 2, hidden) float32 (h and c per layer)."""
        return jnp.zeros((self.config.layers, 2, self.config.hidden), jnp.float32)

    def features(self, frame: np.ndarray) -> np.ndarray:
        """One raw frame of the stream (e.g. (50, 3) OpenPose keypoints) -> its (F,) float32 features."""
        x_F = self.feature_fn(frame)
        if x_F.shape != (self.num_features,):
            raise UserError(f"frame of shape {np.shape(frame)} gives {x_F.shape} features, the run has {self.num_features}")
        if not np.isfinite(x_F).all():  # a NaN fed to the step would stay in the carried state for good
            raise UserError("frame gives NaN or inf features (values beyond float32?); it is left out")
        return x_F

    def warm_up(self) -> None:
        """Compile the step now, so the first real frame is not timed with the compilation."""
        jax.block_until_ready(self.step(self.init_state(), np.zeros(self.num_features, np.float32)))

    def run(self, features_TF: np.ndarray) -> np.ndarray:
        """(T, F) features of one stream -> (T, K) probabilities, frame by frame through ``step``."""
        state, out = self.init_state(), []
        for x_F in np.asarray(features_TF, np.float32):
            state, probs = self.step(state, x_F)
            out.append(probs)
        return np.asarray(jnp.stack(out)) if out else np.zeros((0, self.config.num_classes), np.float32)


def load_recogniser(workdir: str | Path, step: int | None = None, data: str | Path | None = None) -> Recogniser:
    """The streaming recogniser of a finished LSTM run (its latest or given checkpoint). A run whose stream was
    normalised per sample (``--center sample``, ``--body_rotate``, ``--body_scale``) is refused; one centred per
    frame (``--center frame``) streams, with the reference joints from its dataset's manifest (``data``, else the
    recorded path)."""
    workdir = Path(workdir)
    record = checkpoint.read_run(workdir)
    if record.get("task") != "lstm":
        raise RunError(f"{workdir / 'run.json'}: a {record.get('task')!r} run; the streaming recogniser needs an LSTM run "
                       "(experiments.online --window FRAMES runs a window model on a sliding window)")
    stream = record["data_config"]["streams"][0]  # a stream dataset's second stream is its per-frame labels
    if problem := streaming_problem(record.get("train_config", {}).get("crop")):
        raise RunError(f"{workdir / 'run.json'}: {problem}")
    if record["data_config"].get("align_3d"):
        raise RunError(
            f"{workdir / 'run.json'}: trained with align_3d, whose body frame comes from the whole sequence; "
            "a live stream cannot be aligned frame by frame"
        )
    spatial, modality = runtime.input_specs(record, workdir, data)
    runtime.check_streamable(spatial, workdir / "run.json", modality)
    config = lstm.config_from_dict(record["model_config"])
    state = checkpoint.restore_state(lstm.task(config, stream), workdir, record, step)
    norm = checkpoint.normalizers_of(record)[stream]
    return Recogniser.create(config, state.params, norm, classes=record["classes"], stream=stream, spatial=spatial,
                            modality=modality)
