"""The training side: the loop's settings and the budget rule (``config``, JAX-free), augmentation inside the
step (``augment``), the pure train and eval steps (``steps``), the loop (``loop``), vmapped loss-weight sweeps
(``sweep``) and the jaxpr rewrites they use (``jaxpr_rewrites``)."""
