"""Plumbing shared by the command lines (smile.py, collect_demos.py, baselines, the launcher); none of the method.

    flags ........ parse_args: one flag per dataclass field, ranges checked; task ids, devices; `fail`: one line, exit
    demos ........ load_dataset: the collect_demos.py .npz, checked before anything is written
    evaluation ... make_env, Actor, evaluate: deterministic evaluation episodes with SB3's evaluate_policy
    rundir ....... RunFolder (atomic files, resume, --force), config.json / summary.json, signals, `launch`
"""

from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent  # the repository
