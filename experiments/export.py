"""Export a trained run to ONNX: graphs plus a JSON sidecar that run without JAX (docs/DEPLOY.md).

    python -m experiments.export --workdir runs/restcn --format onnx --out deploy/restcn.onnx
    python -m experiments.export --workdir runs/lstm --format onnx --out deploy/lstm.onnx
        # deploy/lstm.onnx (whole sequences), deploy/lstm.step.onnx (one streaming frame), deploy/lstm.json

Res-TCN and the hallucination net give x (B, T, F), mask (B, T) -> probs (B, K) (the hallucination
net's 2D-only predictor, no 3D weights in the file); the LSTM gives per-frame probs (B, T, K) and a
streaming step x (B, F), state (L, 2, B, H) -> probs (B, K), state_out. The input normaliser is
inside the graphs; the sidecar names the stream's feature function, the run's per-sample spatial
normalisation (--center / --body_rotate / --body_scale, with its reference joints: read from the
dataset's manifest, at the run's recorded data path or --data), classes and evaluation window.
Needs the export extra: pip install -e '.[export]'.
"""

from __future__ import annotations

import json
import sys

from experiments import cli
from jaxgest.errors import UserError


def _export(export, args) -> list:
    """One run's files; for a multi-stream run every member's (OUT.<modality>.onnx ...) and the fused OUT.json."""
    from pathlib import Path

    from jaxgest.evaluation import fusion

    if not fusion.is_multistream(args.workdir):
        return export.export_run(args.workdir, args.out, args.step, args.data)
    rec = fusion.read_record(args.workdir)
    out = Path(args.out) if args.out else Path(args.workdir) / "export" / "model.onnx"
    if out.suffix != ".onnx":
        raise UserError(f"--out {out}: the file name must end in .onnx")
    written, files = [], []
    for m in rec["members"]:
        member = out.with_name(f"{out.stem}.{m['modality']}.onnx")
        written += export.export_run(Path(args.workdir) / m["modality"], member, args.step, args.data)
        files.append(member)
    names = [m["modality"] for m in rec["members"]]
    return [
        *written,
        fusion.write_fused_sidecar(out.with_suffix(".json"), files, [m["weight"] for m in rec["members"]], names),
    ]


def main(argv: list[str] | None = None) -> list[str]:
    p = cli.parser("experiments.export", __doc__, show_defaults=True)
    p.add_argument("--workdir", required=True, help="a finished run (experiments.train)")
    p.add_argument("--format", default="onnx", choices=("onnx",), help="export format")
    p.add_argument("--out", default=None, help="the .onnx file to write (default: WORKDIR/export/model.onnx)")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
    p.add_argument(
        "--data",
        default=None,
        metavar="DIR",
        help="the run's dataset, when it has moved: a spatially normalised run reads its manifest.json "
        "(default: the path in WORKDIR/run.json)",
    )
    args = p.parse_args(argv)
    from jaxgest.serving import export

    try:
        written = [str(f) for f in _export(export, args)]
    except UserError as e:
        sys.exit(f"error: {e}")
    print(json.dumps({"written": written}))
    return written


if __name__ == "__main__":
    main()
