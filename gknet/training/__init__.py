"""Training GKNet (the user-facing entry is :mod:`gknet.train`; its docstring describes a run).

The package, in the order a run uses it (each module imports only those above it)::

    config.py   TrainConfig (every setting, checked), the presets' defaults, config files, k-fold keys
    logs.py     steps.csv / epochs.csv (cut back on resume) and the rerun scalars
    setup.py    process group, device, resume check, datasets, the network and its --init, the loader
    run.py      one run's state and steps (train step, epoch, validation, checkpoints), train()
"""
