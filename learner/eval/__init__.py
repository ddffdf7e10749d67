"""Evaluation: the scores (R-MSE, S-MSE, coverage, silhouette), ``mmgail eval``/``generate``,
figures and the decoded motion outputs."""
