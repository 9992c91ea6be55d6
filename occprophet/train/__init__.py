"""Training: the steps without Ray, what each Ray worker runs, and the driver that starts them.

* :mod:`.steps`: the loop's state (model, optimizer, RNG, best score) and its train / validate steps;
* :mod:`.worker`: the function every Ray Train worker runs around them (restore, report, track);
* :mod:`.driver`: checks, Ray, ``TorchTrainer.fit`` and the run's summary;
* :mod:`.run_spec`: how and where a run executes, typed, from the CLI to the workers;
* :mod:`.model_setup`: the criterion, mixed precision and activation recompute of the model;
* :mod:`.optim` (the official recipe), :mod:`.resources`, :mod:`.preflight`, :mod:`.failures`.
"""
