"""The JAX backend of the live recogniser: a trained LSTM run one frame at a time (``JaxRecogniser``).

    rec = serving.load_recogniser("runs/lstm")           # or JaxRecogniser.create(config, params, normalizer)
    state = rec.init_state()
    for keypoints_50_3 in frames:                        # one OpenPose frame (50, 3), or any stream's frame
        state, probs_K = rec.step(state, rec.features(keypoints_50_3))
        command = command_filter.update(np.asarray(probs_K))   # a class name, or None ("none")

The protocol, its frame check and run loop are ``jaxgest.serving.recogniser.Recogniser``'s; the command filter,
``FilterConfig`` and ``PersonTracker`` live in ``jaxgest.serving.command_filter`` (numpy only, so the exported
recogniser of ``jaxgest.serving.onnx_runtime`` uses them without JAX).

``step`` is one jitted program whose carry (``(layers, 2, hidden)`` float32) is donated, so
the steady state allocates no new device buffers and never recompiles. The feature
normalisation is the training run's (WORKDIR/run.json "normalizers"), applied inside the
step with the same float32 arithmetic as ``jaxgest.data.pipeline.Normalizer``; ``features`` applies
the stream's per-frame feature function first (``skeleton.openpose_features`` for
``openpose``; ``recogniser.frame_features``), exactly as ``jaxgest.data.pipeline.load_split`` does for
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

from jaxgest.data import pipeline as data_lib
from jaxgest.devices import cpu
from jaxgest.errors import UserError
from jaxgest.models import lstm
from jaxgest.runs import checkpoint
from jaxgest.serving import onnx_runtime as runtime
from jaxgest.serving import recogniser as protocol
from jaxgest.training.config import streaming_problem

__all__ = ["JaxRecogniser", "RunError", "from_run"]


class RunError(UserError):
    """A workdir that cannot drive the streaming recogniser (names the file and the problem)."""


@dataclasses.dataclass(frozen=True)
class JaxRecogniser(protocol.Recogniser):
    """A trained LSTM as a per-frame function ``step(state, features_F) -> (state, probs_K)``:
    the jitted step itself."""

    config: lstm.LSTMConfig
    classes: tuple[str, ...]
    stream: str
    num_features: int
    # the jitted step itself, no method around it (keyword: a field would otherwise default to the protocol's step)
    step: Callable[[jax.Array, Any], tuple[jax.Array, jax.Array]] = dataclasses.field(kw_only=True)
    feature_fn: Callable[[np.ndarray], np.ndarray]
    has = "the run has"  # the frame check's wording (a class attribute, not a field)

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
    ) -> JaxRecogniser:
        """Jit the one-frame step for these parameters and this training normaliser; ``spatial``: the run's
        spatial normalisation (``runtime.input_specs``), which a stream applies only per frame (``--center frame``)."""
        protocol.check_streamable(spatial, f"stream {stream!r}", modality)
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
        return JaxRecogniser(
            config=config,
            classes=classes,
            stream=stream,
            num_features=int(mean_F.shape[0]),
            step=cpu.jit(step, donate_argnums=0),
            feature_fn=lambda frame: protocol.frame_features(frame, stream, spatial, modality),
        )

    def init_state(self) -> jax.Array:
        """The all-zero carry of a new stream, (layers, 2, hidden) float32 (h and c per layer)."""
        return jnp.zeros((self.config.layers, 2, self.config.hidden), jnp.float32)

    def frame_features(self, frame: np.ndarray) -> np.ndarray:
        return self.feature_fn(frame)


def from_run(workdir: str | Path, step: int | None = None, data: str | Path | None = None) -> JaxRecogniser:
    """The streaming recogniser of a finished LSTM run (its latest or given checkpoint; ``serving.load_recogniser``
    of a run directory). A run whose stream was normalised per sample (``--center sample``, ``--body_rotate``,
    ``--body_scale``) is refused; one centred per frame (``--center frame``) streams, with the reference joints from
    its dataset's manifest (``data``, else the recorded path)."""
    workdir = Path(workdir)
    record = checkpoint.read_run(workdir)
    if record.get("task") != "lstm":
        raise RunError(
            f"{workdir / 'run.json'}: a {record.get('task')!r} run; the streaming recogniser needs an LSTM run "
            "(experiments.online --window FRAMES runs a window model on a sliding window)"
        )
    stream = record["data_config"]["streams"][0]  # a stream dataset's second stream is its per-frame labels
    if problem := streaming_problem(record.get("train_config", {}).get("crop")):
        raise RunError(f"{workdir / 'run.json'}: {problem}")
    if record["data_config"].get("align_3d"):
        raise RunError(
            f"{workdir / 'run.json'}: trained with align_3d, whose body frame comes from the whole sequence; "
            "a live stream cannot be aligned frame by frame"
        )
    spatial, modality = runtime.input_specs(record, workdir, data)
    protocol.check_streamable(spatial, workdir / "run.json", modality)
    config = lstm.config_from_dict(record["model_config"])
    state = checkpoint.restore_state(lstm.task(config, stream), workdir, record, step)
    norm = checkpoint.normalizers_of(record)[stream]
    return JaxRecogniser.create(
        config, state.params, norm, classes=record["classes"], stream=stream, spatial=spatial, modality=modality
    )
