"""The command line: one flag per field of a dataclass, checked ranges, task ids and devices, one-line errors."""

from __future__ import annotations

import argparse
import math
import re
import sys
from dataclasses import field, fields

import numpy as np

ENVS = ("HalfCheetah-v4", "Hopper-v4", "Walker2d-v4", "Ant-v4", "Humanoid-v4", "Reacher-v4")


def fail(message: str, code: int = 1):
    """One clear line on stderr and exit `code` (2: usage error), no traceback; a progress bar on the screen is
    cleared first, so the line starts on a line of its own."""
    from tqdm import tqdm

    with tqdm.external_write_mode(file=sys.stderr):
        print(f"error: {message}", file=sys.stderr)
    raise SystemExit(code)


RANGES = {">0": lambda v: v > 0 and math.isfinite(v), ">=0": lambda v: 0 <= v < math.inf,
          ">=1": lambda v: v >= 1, "[0,1)": lambda v: 0 <= v < 1, "[0,1]": lambda v: 0 <= v <= 1}


def arg(default, help, valid=None, choices=None):
    """A dataclass field that is also a flag; `valid` is its range (a key of RANGES), checked by check_ranges."""
    return field(default=default, metadata={"help": help, "valid": valid, "choices": choices})


def check_ranges(obj):
    """ValueError (a usage error) for the first field outside its declared range."""
    for f in fields(obj):
        v, valid = getattr(obj, f.name), f.metadata.get("valid")
        if valid and v is not None and not RANGES[valid](v):
            raise ValueError(f"--{f.name.replace('_', '-')} must be {valid.replace(',', ', ')} (got {v})")


def parse_args(argv, cls, description):
    """argparse built from the dataclass `cls`: one flag per field, booleans as --flag/--no-flag.
    A ValueError from cls.__post_init__ (a value out of range) is a usage error: exit 2."""
    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for f in fields(cls):
        flag, kw = "--" + f.name.replace("_", "-"), {"help": f.metadata["help"], "default": f.default}
        if f.type == "bool":
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, **kw)
        else:
            typ = {"int": int, "float": float, "str": str}[f.type.split(" ")[0]]
            parser.add_argument(flag, type=typ, choices=f.metadata.get("choices"), **kw)
    try:
        return cls(**vars(parser.parse_args(argv)))
    except ValueError as e:
        parser.error(str(e))


def seed_everything(seed: int):
    import random

    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def env_or_datasets(env: str | None, dataset: str | None, default: str = "HalfCheetah-v4") -> str:
    """--env, else the env id the data set records (a Minari data set's env spec, an .npz's env_id), else the
    default task when no data set is given either."""
    if env:
        return env
    from pathlib import Path

    from plumbing import demos

    if dataset is None or not (str(dataset).startswith(demos.MINARI) or Path(dataset).exists()):
        return default  # no file: loading it says how to make one
    recorded = demos.env_of(dataset)
    if not recorded:
        raise ValueError(f"--dataset {dataset} records no env id: pass --env")
    return recorded


def check_env_id(env_id: str):
    """Reject pre-v4 MuJoCo ids before gymnasium's own (confusing) error about gymnasium-robotics."""
    m = re.fullmatch(r"(.+)-v([0-3])", env_id)
    if m and m.group(1) in {e.split("-")[0] for e in ENVS}:
        raise ValueError(f"--env {env_id}: this implementation uses the MuJoCo -v4 tasks (try {m.group(1)}-v4)")


def check_device(device: str):
    if device not in ("auto", "cpu") and not re.fullmatch(r"cuda(:\d+)?", device):
        raise ValueError(f"--device must be 'auto', 'cpu' or 'cuda', not {device!r}")
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise ValueError(f"--device {device}: CUDA is not available on this machine (use --device cpu)")
