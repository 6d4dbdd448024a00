"""The serving side: a trained run as a recogniser. The JAX backends (``classifier``: whole recordings,
``streaming``: one frame at a time), the ONNX export (``export``) and its JAX-free runtime (``onnx_runtime``), the
gesture-to-command filter (``command_filter``), the live camera loop (``live``) and the drone link (``drone``)."""
