"""Evaluation: trajectory error, Kümmerle relations metric, association accuracy, consistency."""
