"""Evaluation: trajectory error, Kümmerle relations metric, association accuracy, consistency.

Pure functions on arrays returning result objects (:mod:`vorslam.evaluate.run`); reading
the files they score is :mod:`vorslam.io.runs`' job, and ``vorslam eval``
(:mod:`vorslam.cli.eval`) joins the two.
"""
