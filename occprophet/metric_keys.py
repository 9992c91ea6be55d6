"""The MLflow keys of the validation metrics :mod:`occprophet.metrics` computes.

Torch-free on purpose: checking a sweep spec's metric, or naming it in a report, must not load
the model.
"""

#: the validation metric that ranks checkpoints and sweeps (the paper's headline ~IoU_f on GMO)
SCORE_METRIC = "val/iou_f_pooled/gmo"
