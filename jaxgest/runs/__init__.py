"""A run directory: run.json and the orbax checkpoints (``checkpoint``), dataclasses to and from JSON
(``serialize``), and what a run logs for its reader: metrics.jsonl, TensorBoard events (``metrics_log``)."""
