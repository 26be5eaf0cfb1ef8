"""The training engine that every network of the suite runs through (pose networks, their shared
pretraining, the detector).

- :mod:`.dist`: the process group (torchrun), the device, threads and precision;
- :mod:`.run_folder`: the run folder (config.yaml, run.json, the step budgets of a run by minutes)
  and the rules for resuming it;
- :mod:`.checkpoint`: atomic checkpoints, their checked reading, the RNG states;
- :mod:`.metrics`: metrics.jsonl and the curves picture;
- :mod:`.loader`: the deterministic per-step sample stream and its loader;
- :mod:`.engine`: :class:`~.engine.Task` (what a network gives: model, data, losses) and
  :class:`~.engine.Engine` (the loop: the learning-rate schedule, backward, optimizer step,
  logging, validation, checkpoints, resume, training by minutes).

The ``train`` and ``val`` config keys every task shares are ``config.ScheduleConfig`` and
``config.ValSchedule``; a task's config subclasses them.
"""
