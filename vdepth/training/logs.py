"""What a run tells the outside while it trains: ``train_log.jsonl`` (and TensorBoard when it is
installed), the progress bar, and a clean stop on SIGINT/SIGTERM.

The progress bar counts steps out of the run's total for a run bounded by steps (``optim.epochs``,
``optim.max_steps``) and seconds out of ``optim.time_budget_s`` for a run with a time budget, with
the step and steps per second beside it: ``make demo`` trains for 14 minutes, not for its 1000 epochs.
"""
from __future__ import annotations

import json
import signal
from pathlib import Path

__all__ = ["Logger", "StopFlag", "ProgressBar"]


class Logger:
    """train_log.jsonl (and TensorBoard when importable), rank 0 only."""

    def __init__(self, out_dir: Path, append: bool, enabled: bool):
        self.enabled = enabled
        self.path = out_dir / "train_log.jsonl"
        self.tb = None
        if not enabled:
            return
        out_dir.mkdir(parents=True, exist_ok=True)
        self.file = open(self.path, "a" if append else "w", encoding="utf-8")
        try:
            from torch.utils.tensorboard import SummaryWriter
            self.tb = SummaryWriter(str(out_dir / "tb"))
        except ImportError:  # TensorBoard is optional
            self.tb = None

    def write(self, record: dict) -> None:
        if not self.enabled:
            return
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()
        if self.tb is not None:
            for k, v in record.items():
                if isinstance(v, (int, float)) and k not in ("step", "epoch"):
                    self.tb.add_scalar(f"{record.get('kind', 'train')}/{k}", v, record.get("step", 0))

    def close(self) -> None:
        if self.enabled:
            self.file.close()
            if self.tb is not None:
                self.tb.close()


class StopFlag:
    """SIGINT/SIGTERM set a flag the loop checks every step (a second SIGINT interrupts at once)."""

    def __init__(self):
        self.signal_name: str | None = None
        self._old = {}

    def _handler(self, signum, frame):
        if self.signal_name is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signal_name = signal.Signals(signum).name

    def __enter__(self):
        for s in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[s] = signal.signal(s, self._handler)
            except ValueError:  # not the main thread: no handler, the run cannot be stopped by signal
                pass
        return self

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)
        return False


class ProgressBar:
    """fit's tqdm bar (rank 0, ``runtime.progress``).

    ``time_budget_s`` None: steps out of ``total_steps`` (the step-bounded run), with the loss and the
    samples per second beside them. Otherwise seconds of this invocation out of the budget (what stops
    the run), with the step (``step=120/66000`` when a step total exists) and the steps per second.
    ``elapsed_s``: seconds of the budget already spent when the bar is made (the run's setup).
    """

    def __init__(self, total_steps: int, step: int, time_budget_s: float | None = None, elapsed_s: float = 0.0,
                 file=None):
        from tqdm.auto import tqdm

        self.total_steps, self.by_time = int(total_steps), time_budget_s is not None
        if self.by_time:
            budget = float(time_budget_s)
            self.tqdm = tqdm(total=budget, initial=min(max(elapsed_s, 0.0), budget), unit="s", desc="train",
                             dynamic_ncols=True, file=file,
                             bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f} s "
                                        "[{elapsed}<{remaining}{postfix}]")
        else:
            self.tqdm = tqdm(total=self.total_steps, initial=min(step, self.total_steps), desc="train",
                             dynamic_ncols=True, file=file)

    def update(self, elapsed_s: float) -> None:
        """After each step: one more step, or the seconds of the budget spent so far."""
        if self.by_time:
            self.tqdm.update(max(0.0, min(elapsed_s, self.tqdm.total) - self.tqdm.n))
        else:
            self.tqdm.update(1)

    def show(self, step: int, loss: float, samples_per_s: float, steps_per_s: float) -> None:
        """At each logged step: the numbers beside the bar."""
        if self.by_time:
            of = f"/{self.total_steps}" if self.total_steps else ""
            self.tqdm.set_postfix_str(f"step={step}{of}, {steps_per_s:.2f} steps/s, loss={loss:.4f}")
        else:
            self.tqdm.set_postfix(loss=f"{loss:.4f}", sps=f"{samples_per_s:.2f}")

    def close(self) -> None:
        self.tqdm.close()
