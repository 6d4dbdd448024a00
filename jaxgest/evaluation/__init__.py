"""Scoring a run: classification metrics (``metrics``), early detection (``early``), multi-stream fusion
(``fusion``) and the plots of a report (``plots``)."""
