"""The MLflow tags of a sweep's parent run and its trials (written by :mod:`.run`, read by
:mod:`.report`)."""

ROLE_TAG = "occprophet.role"  # "sweep" on the parent run
SWEEP_TAG = "occprophet.sweep"  # the sweep name, on parent and children
VARIANT_TAG = "occprophet.sweep_variant"
LABEL_TAG = "occprophet.sweep_label"
SEED_TAG = "occprophet.sweep_seed"
STOPPED_TAG = "occprophet.sweep_stopped_early"
PARAM_TAG_PREFIX = "occprophet.sweep_param."  # + the searched key, on a searched sweep's trials
