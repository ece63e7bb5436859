"""Evaluation, on top of everything else: the paper's causal metrics (``metrics``), a split scored by
the streaming predictor (``split``: ``evaluate_split``, ``fit_validated``, training with it as the
validation, and ``fit_and_score``, both and the test metrics; re-exported here), reports and plots
(``report``), closed loops in simulation (``closed_loop``, ``closed_loop_mjx``) and the Fail-Detect /
FIPER baselines (``faildetect``, ``bc_policy``, ``baselines``)."""

from prefail_jax.evaluation.split import (check_features_match, evaluate_split, fit_and_score, fit_validated,
                                          format_metric, metrics_table, predict_dataset, result_table, split_validator,
                                          trajectory_frames)

__all__ = ["check_features_match", "evaluate_split", "fit_and_score", "fit_validated", "format_metric", "metrics_table",
           "predict_dataset", "result_table", "split_validator", "trajectory_frames"]
