"""Every MLflow / result key of the metrics, in one place.

:mod:`occprophet.metrics` computes keys ``<family>/<class>`` (``iou_f_pooled/gmo``); training logs
them under ``val/``, its step statistics under ``train/``, the checkpoint ranking under ``best/``;
``occprophet evaluate --log-mlflow`` under ``eval/<split>/``.

Torch-free on purpose: checking a sweep spec's metric, or naming it in a report, must not load
the model.
"""

VAL, TRAIN, BEST = "val/", "train/", "best/"

#: the GMO metrics the tables show: summary key -> ``OccupancyMetric.compute()`` key (percent)
GMO_KEYS = {"iou_c": "iou_c/gmo", "iou_f": "iou_f/gmo", "iou_f_pooled": "iou_f_pooled/gmo"}

#: the validation metric that ranks checkpoints and sweeps (the paper's headline ~IoU_f on GMO)
SCORE_METRIC = VAL + GMO_KEYS["iou_f_pooled"]
#: the best validation score so far and the step it was reached at (reported with every result)
BEST_SCORE, BEST_STEP = BEST + "score", BEST + "step"
#: validation losses, beside the metrics
VAL_LOSS, VAL_LOSS_OCCUPANCY = VAL + "loss", VAL + "loss_occupancy"


def eval_key(split: str, key: str) -> str:
    """Where ``occprophet evaluate --log-mlflow`` logs ``key`` of ``split``."""
    return f"eval/{split}/{key}"
