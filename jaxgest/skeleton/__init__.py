"""The skeleton side: joint layouts (``layouts``), their graphs for graph convolutions (``graphs``), and the
per-frame features computed from joints: bones, motion (``features``). numpy only, no JAX."""
