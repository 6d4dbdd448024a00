"""Scoring: classification metrics from class scores (``metrics``) and the fusion of several streams' scores
with the record of a multi-stream run (``fusion``); numpy only."""
