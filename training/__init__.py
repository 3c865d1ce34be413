"""The training component: the resumable loop and what it is made of, one job a module.

    loop.py        train(env, config, task): the loop, checkpoints, resume, the summary
    env.py         RunEnv: what the loop needs of the process (folders, seed, placement)
    config.py      TrainConfig, DataSpec, StepInfo
    task.py        TrainTask: a program's hooks; replicate, the default parallelize
    data.py        the DataSource protocol, EpochSource, ShuffledSource
    rng.py         per-rank seeding; capture and restore of the RNG states
    stops.py       preemption flag, non-finite watch, TrainingStopped
    reporting.py   metrics.jsonl, TensorBoard, the progress line and progress.json
    selection.py   Selection, Chosen, BestSnapshots: which validation is exported
    optim.py       optimizers and schedules: config objects, a registry each
    parallel.py    activation checkpointing, FSDP2 ZeRO-2 sharding
    validation.py  Validator (a fixed val loss), ValLog (val.jsonl)
    device.py      Placement, placement (the device: base.device)

It imports base, artifacts, torch and third-party packages only: nothing of the
pipeline, the model or the driving data.  A stage program builds its RunEnv from its
StageContext (`tasks/env.py`).
"""
