"""The data side: the shard format (``format``) with its writer (``shards``) and reader (``reader``), evaluation
splits (``splits``), a run's host pipeline (``pipeline``: features, normalisation, batching), the built-in
synthetic set (``synthetic``) and continuous streams of clips (``streams``). numpy only, no JAX."""
