"""The JAX backend of the whole-recording classifier: a trained run's ``recogniser.Classifier``.

    clf = serving.load_classifier("runs/restcn")      # a run directory: this module's ``from_run``
    probs_NK = clf.probabilities([x3d_TMJD, ...])     # raw recordings of the run's (first) stream

The same ``jaxgest.serving.recogniser.Classifier`` as an exported model's (features with the run's spatial
normalisation, ``recogniser.sequence_features``; evaluation window, padding and mask from
``recogniser.prepare``), with the model's ``predictor`` as its forward pass:
Res-TCN softmax, the hallucination net's 2D-only fused softmax, the LSTM's per-frame softmax
(its last valid frame is the answer, as evaluation's ``last``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from jaxgest import models
from jaxgest.errors import UserError
from jaxgest.models.task import Task
from jaxgest.runs import checkpoint
from jaxgest.serving import onnx_runtime as runtime
from jaxgest.serving import recogniser as protocol


def restore(workdir: str | Path, step: int | None = None) -> tuple[dict[str, Any], Task, dict[str, Any]]:
    """(run.json, Task, {'params', 'batch_stats'}) of a run's latest (or given) checkpoint."""
    record = checkpoint.read_run(workdir)
    task = models.task_from_record(record)
    state = checkpoint.restore_state(task, workdir, record, step)
    return record, task, {"params": state.params, "batch_stats": state.batch_stats}


def from_run(workdir: str | Path, step: int | None = None, data: str | Path | None = None) -> protocol.Classifier:
    """The run's model as ``probabilities(raws) -> (N, K)`` (``serving.load_classifier`` of a run directory); inputs
    are normalised as in training (a run with ``--center`` / ``--body_rotate`` / ``--body_scale`` reads its dataset's
    manifest: at ``data``, else the recorded path; ``runtime.input_specs``). A multi-stream run is one
    ``fusion.FusedClassifier`` of its members."""
    from jaxgest.evaluation import fusion

    if fusion.is_multistream(workdir):
        rec = fusion.read_record(workdir)
        names = [m["modality"] for m in rec["members"]]
        return fusion.FusedClassifier(
            [from_run(Path(workdir) / m, step, data) for m in names], [m["weight"] for m in rec["members"]], names
        )
    record, task, variables = restore(workdir, step)
    module = models.get(record["task"])
    if not hasattr(module, "predictor"):
        raise UserError(f"{Path(workdir) / 'run.json'}: model {record['task']!r} has no predictor for inference")
    predict = module.predictor(task.config, variables)
    meta = runtime.model_meta(record, {}, workdir, data)
    norm = checkpoint.normalizers_of(record)[meta["stream"]]
    return protocol.Classifier(meta, lambda x_BTF, mask_BT: np.asarray(predict(norm(x_BTF), mask_BT)))
