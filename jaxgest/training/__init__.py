"""The training side: the loop (``loop``), the pure train and eval steps (``steps``), the loop's settings and the
budget rule (``config``), vmapped loss-weight sweeps (``sweep``) and the jaxpr rewrites they use (``jaxpr_rewrites``)."""
