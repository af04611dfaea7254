"""Evaluation: the published metrics (:mod:`mmar.eval.metrics`) and the evaluation protocol."""
