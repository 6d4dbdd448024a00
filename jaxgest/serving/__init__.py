"""The serving side: a trained run or its export as a live recogniser or a whole-recording classifier.

    from jaxgest import serving
    rec = serving.load_recogniser("runs/lstm")           # a run directory: JAX; "deploy/lstm.onnx": onnxruntime
    clf = serving.load_classifier("deploy/restcn.onnx")  # an export never imports JAX

One protocol (``recogniser``: ``Recogniser``, ``Classifier`` and the input features both backends apply), two
backends (JAX: ``streaming``, ``classifier``; onnxruntime: ``onnx_runtime``, with the sidecar reader), the ONNX
export (``export``), the gesture-to-command filter (``command_filter``), the live camera loop and its sliding
window recogniser (``live``), the drone link (``drone``) and early detection: accuracy by the fraction of a
recording seen (``early``). This package imports nothing until a loader is called
(the loaders live here, above the backends they choose between).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from jaxgest.serving.recogniser import Classifier, Recogniser

BACKENDS = ("jax", "onnx")


def backend_of(path: str | Path, backend: str | None = None) -> str:
    """``backend``, else the path's: an export (FILE.onnx, FILE.step.onnx, a fused FILE.json) runs in onnxruntime,
    anything else is a run directory (JAX)."""
    if backend is None:
        return "onnx" if Path(path).suffix in (".onnx", ".json") else "jax"
    if backend not in BACKENDS:
        raise ValueError(f"backend {backend!r} is not one of {BACKENDS}")
    return backend


def _run_only(path: str | Path, step: int | None, data: str | Path | None) -> None:
    from jaxgest.errors import UserError

    if step is not None or data is not None:
        raise UserError(
            f"{path}: an exported model is one checkpoint whose sidecar holds its dataset's specs; "
            "step and data apply to a run directory"
        )


def load_recogniser(
    path: str | Path, *, step: int | None = None, data: str | Path | None = None, backend: str | None = None
) -> Recogniser:
    """The live recogniser of a finished LSTM run directory (JAX, its latest or ``step``'s checkpoint; ``data``: its
    dataset when moved) or of its export (FILE.onnx / FILE.step.onnx: onnxruntime, one thread, no JAX import).
    ``backend`` ("jax", "onnx") overrides the choice by path (a CLI whose flag names the backend)."""
    if backend_of(path, backend) == "onnx":
        from jaxgest.serving import onnx_runtime

        _run_only(path, step, data)
        return onnx_runtime.recogniser_from_export(path)
    from jaxgest.serving import streaming

    return streaming.from_run(path, step, data)


def load_classifier(
    path: str | Path,
    *,
    step: int | None = None,
    data: str | Path | None = None,
    threads: int | None = None,
    backend: str | None = None,
) -> Classifier | Any:
    """The whole-recording classifier (``probabilities(raws) -> (N, K)``) of a finished run directory (JAX; ``step``,
    ``data`` as ``load_recogniser``) or of its export (FILE.onnx, or a multi-stream export's FILE.json: onnxruntime
    with ``threads`` per session, no JAX import); a multi-stream run or export is one ``fusion.FusedClassifier``."""
    if backend_of(path, backend) == "onnx":
        from jaxgest.serving import onnx_runtime

        _run_only(path, step, data)
        return onnx_runtime.classifier_from_export(path, threads)
    from jaxgest.serving import classifier

    return classifier.from_run(path, step, data)
