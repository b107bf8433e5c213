"""The parts of :func:`vdepth.train.fit`, one job each; ``vdepth.train`` holds the loop itself and the CLI.

- :mod:`~vdepth.training.datasets`: the datasets and loaders ``[data]`` describes (validation, holdout, epoch order)
- :mod:`~vdepth.training.distributed`: the device and the torchrun process group
- :mod:`~vdepth.training.step`: one optimiser step of eq. 11 (micro-batches, DDP, non-finite steps)
- :mod:`~vdepth.training.ema`: the moving average of the weights (``optim.ema_decay``)
- :mod:`~vdepth.training.validation`: held-out errors and depth metrics, disparity samples, the best checkpoint's metric
- :mod:`~vdepth.training.logs`: ``train_log.jsonl`` (and TensorBoard), the progress bar, stopping on a signal
"""
