"""Demonstrations: the collect_demos.py .npz format, checked at load before a run writes anything."""

from __future__ import annotations

import hashlib
import sys
import warnings
import zipfile
import zlib
from pathlib import Path

import numpy as np

from plumbing.flags import fail

DATA_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts", "traj_lengths")
FAR_OUTSIDE = 5.0  # warn when an action lies more than 5 half-widths of the box from its centre


def load_dataset(path, env, extra=(), allow_env_mismatch: bool = False, strict: bool = False) -> dict:
    """Read and check a data set (format in collect_demos.py) against env's spaces; floats become float32.
    `extra` names per-trajectory keys a caller needs (the baselines), None where absent.
    Every problem is one line and exit 1, before the run writes anything."""
    path = Path(path)
    env_id = env.spec.id
    if not path.exists():
        fail(f"no data set at {path}. Make one with:\n    python collect_demos.py --env {env_id}   (or pass --dataset PATH)")
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as e:
        fail(f"cannot read {path}: not a complete .npz data set ({type(e).__name__}: {str(e).splitlines()[0]})")
    missing = [k for k in DATA_KEYS if k not in data]
    if missing:
        fail(f"{path} lacks {missing}; expected the collect_demos.py format")
    data_env = str(data["env_id"]) if "env_id" in data else None
    obs, act, lengths = data["observations"], data["actions"], data["traj_lengths"]
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    N = len(obs)
    if obs.shape != (N, obs_dim) or act.shape != (N, act_dim):
        fail(f"{path} has observations {obs.shape} and actions {act.shape}, but {env_id} needs (N, {obs_dim}) "
             f"and (N, {act_dim})" + (f" (the file was made for {data_env})" if data_env else ""))
    for k in ("rewards", "terminals", "timeouts"):
        if data[k].shape != (N,):
            fail(f"{path}: {k} has shape {data[k].shape}, expected ({N},)")
    if lengths.ndim != 1 or len(lengths) == 0:
        fail(f"{path} holds no trajectory (traj_lengths has shape {lengths.shape})")
    if not np.issubdtype(lengths.dtype, np.number) or not np.all(np.isfinite(lengths)) or np.any(lengths != np.round(lengths)):
        fail(f"{path}: traj_lengths must be whole numbers")
    lengths = data["traj_lengths"] = lengths.astype(np.int64)
    if (lengths < 1).any() or lengths.sum() != N:
        fail(f"{path}: traj_lengths sum to {lengths.sum()} (min {lengths.min()}), not N = {N} transitions of >= 1 step")
    for k in ("observations", "actions", "rewards"):
        if not np.issubdtype(data[k].dtype, np.number):
            fail(f"{path}: {k} is not numeric ({data[k].dtype})")
        with np.errstate(over="ignore"):
            data[k] = data[k].astype(np.float32, copy=False)  # what the networks see: checked after the cast
        bad = int(np.size(data[k]) - np.isfinite(data[k]).sum())
        if bad:
            fail(f"{path}: {k} holds {bad} values that are not finite in float32 (NaN, inf, or beyond +-3.4e38)")
    outliers = out_of_scale_rows(data["observations"])
    if outliers:
        rows, columns = outliers
        line = (f"{path}: {rows} of {N} rows hold observations far out of scale in column(s) {columns}: they set the "
                f"standard deviation that standardises every row, squashing all other rows toward 0")
        if strict:
            fail(line + " (--strict)")
        print(f"warning: {line}; check the data (--strict refuses it)", file=sys.stderr)
    low, high = env.action_space.low, env.action_space.high
    centre, half = (high + low) / 2, (high - low) / 2
    far = float(np.mean(np.abs(data["actions"] - centre) > FAR_OUTSIDE * half))
    if far > 0:
        print(f"warning: {100 * far:.2f}% of the action entries in {path} lie more than {FAR_OUTSIDE:g}x the box's "
              f"half-width outside {env_id}'s action box: check the data's action scale", file=sys.stderr)
    for k in extra:
        if k in data and data[k].shape != (len(lengths),):
            fail(f"{path}: {k} has shape {data[k].shape}, expected one value per trajectory ({len(lengths)},)")
    if data_env and data_env != env_id:
        if not allow_env_mismatch:
            fail(f"{path} was made for {data_env}, not {env_id}: pass --env {data_env}, or --allow-env-mismatch to "
                 f"train on it anyway")
        print(f"warning: {path} was made for {data_env}, training on {env_id} (--allow-env-mismatch)", file=sys.stderr)
    expert = float(data["expert_return"]) if "expert_return" in data and np.isfinite(data["expert_return"]) else None
    return {**{k: data[k] for k in DATA_KEYS}, **{k: data.get(k) for k in extra}, "expert_return": expert,
            "out_of_scale": outliers}


def divergence_advice(data: dict) -> str:
    """What to try after a non-finite loss: the data when it has rows far out of scale, else the step size."""
    if data.get("out_of_scale"):
        return "the data set has observation rows far out of scale (the warning at the start): check the data"
    return "the last finite weights are kept; try a lower --lr"


def as_tensors(data: dict, device):
    """(observations (N, obs_dim), actions (N, act_dim), traj_id (N,): which trajectory each row belongs to)."""
    import torch

    lengths = torch.as_tensor(data["traj_lengths"], device=device)
    traj_id = torch.repeat_interleave(torch.arange(len(lengths), device=device), lengths)
    return torch.as_tensor(data["observations"], device=device), torch.as_tensor(data["actions"], device=device), traj_id


# A column whose std is this many times its std without its 0.1% most extreme rows. The six data sets of the shipped
# experts reach at most 621, in Humanoid's contact forces (columns 305-315, 358-363: zero but in 0.1-0.2% of the
# rows, up to 1020), which are data; a glitch of 1e6 in 5 of 4132 rows of a unit column gives 3.5e4.
OUT_OF_SCALE = 1e4
TAIL = 0.001  # the share of rows (at least one) left out for the robust std


def out_of_scale_rows(obs: np.ndarray):
    """(rows, columns) where a few rows dominate a column's spread, else None. A column trips when its standard
    deviation is more than OUT_OF_SCALE times the one without its TAIL most extreme rows (far from the median), and
    that one is not 0 (a column that is constant but for a few contacts is data, not damage); the rows counted
    lie more than 100 robust deviations from the median. None of the six shipped experts' data sets trips it."""
    N = len(obs)
    k = max(1, int(np.ceil(TAIL * N)))
    if N <= k + 1:
        return None
    with np.errstate(over="ignore", invalid="ignore"), warnings.catch_warnings():  # near float32's limit: inf
        warnings.simplefilter("ignore", RuntimeWarning)  # a constant column has no rows left for the robust std
        dev = np.abs(obs - np.median(obs, axis=0))  # (N, obs_dim)
        cutoff = np.partition(dev, N - k, axis=0)[N - k]  # per column: the k-th largest deviation
        robust = np.nanstd(np.where(dev < cutoff, obs, np.nan), axis=0)
        trips = (robust > 0) & (obs.std(axis=0) > OUT_OF_SCALE * robust)
    if not trips.any():
        return None
    far = (dev[:, trips] > 100 * robust[trips]).any(axis=1)
    return int(far.sum()), np.flatnonzero(trips).tolist()


def file_sha256(path) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()
