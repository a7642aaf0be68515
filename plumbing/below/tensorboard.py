"""--tensorboard DIR (smile.py and the baselines import this module only for the flag): progress.csv's scalars as
TensorBoard events (torch.utils.tensorboard), one point per evaluation, the step being the samples used; a NaN (no
loss yet) is left out. A resumed run writes only the rows after the last step already in DIR: a kill between the
two writes loses no point and repeats none."""

from pathlib import Path

import numpy as np

TAGS = {"return_mean": "return/mean", "return_std": "return/std", "n_trajectories": "data/trajectories",
        "n_transitions": "data/transitions", "denoiser_loss": "loss/denoiser", "policy_loss": "loss/policy"}


class TensorBoard:
    def __init__(self, logdir, columns: list, resume: bool = False):
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
        from torch.utils.tensorboard import SummaryWriter

        if Path(logdir).exists() and not Path(logdir).is_dir():
            raise ValueError("not a folder")
        self.columns, self.last_step = columns, -1
        for f in sorted(Path(logdir).glob("events.out.tfevents.*")) if resume else []:
            events = EventAccumulator(str(f))
            events.Reload()
            if "return/mean" in events.Tags()["scalars"]:
                self.last_step = max([self.last_step] + [e.step for e in events.Scalars("return/mean")])
        self.writer = SummaryWriter(str(logdir))

    def write(self, rows):
        for row in rows:
            r = dict(zip(self.columns, row))
            if int(r["samples"]) <= self.last_step:
                continue
            for column, tag in TAGS.items():
                if np.isfinite(float(r[column])):
                    self.writer.add_scalar(tag, float(r[column]), int(r["samples"]))
            self.last_step = int(r["samples"])
        self.writer.flush()

    def close(self):
        self.writer.close()
