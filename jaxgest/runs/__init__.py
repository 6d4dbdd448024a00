"""A run directory: run.json, the lock and the orbax checkpoints (``checkpoint``), what a run logs for its reader
(``metrics_log``: metrics.jsonl, TensorBoard events, provenance) and the plots of its report (``plots``)."""
