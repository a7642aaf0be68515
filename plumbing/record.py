"""What only the repository needs of a run, built on smile.py's frame (smile.py never imports this module).

- How committed results record a run: paths relative to the repository (also behind a link), a command line with
  a package's module as -m, the SHA-256 of a data set (a file, or a Minari id's files in the local store).
- The launcher's look at a run folder: is a live process writing there (the folder's flock, see smile.RunFolder)?
- The config keys that earlier versions of smile.py wrote under other names, for reading committed runs.
- The demonstrations' per-trajectory labels (LABELS: return, noise level, checkpoint), which the baselines and the
  results read and SMILE never does, and the data checks beyond smile.py's, which the baselines make: the labels'
  shapes, observation rows far out of scale, actions far outside the task's box.
- Whole files for the repository's own outputs (aggregates, data sets, expert checkpoints): a temporary, then
  os.replace.
"""

from __future__ import annotations

import fcntl
import json
import os
import sys
import warnings
from pathlib import Path

import numpy as np

import smile
from plumbing.below import provenance

ROOT = Path(__file__).resolve().parent.parent  # the repository
RENAMED = {"filter": "filtering", "zero_sigma": "t0_candidate"}  # config keys of earlier versions -> today's
LABELS = ("traj_returns", "traj_noise", "traj_checkpoint")  # per trajectory, where a data set has them
OUT_OF_SCALE, TAIL = 1e4, 0.001  # see out_of_scale_rows
FAR_OUTSIDE = 5.0  # warn when an action lies more than 5 half-widths of the box from its centre


def repo_path(path) -> str:
    """A path as runs record it: relative to the repository where it lies inside it (also behind a link)."""
    for p in (Path(os.path.abspath(path)), Path(path).resolve()):
        if p.is_relative_to(ROOT):
            return str(p.relative_to(ROOT))
    return str(path)


def recorded_argv(argv) -> list:
    """A command line as runs record it: paths repo-relative, a package's module (baselines/__main__.py) as -m."""
    argv = list(argv)
    if argv and argv[0].endswith(".py"):
        script = Path(repo_path(argv[0]))
        if not script.is_absolute() and len(script.parts) > 1:
            argv = ["-m", ".".join(script.with_suffix("").parts).removesuffix(".__main__"), *argv[1:]]
    return [repo_path(a) if os.path.isabs(a) else a for a in argv]


def dataset_sha256(source) -> str:
    """SHA-256 of a data set: its file, or for minari:<id> its files in the store (plumbing/below/formats.py)."""
    if str(source).startswith("minari:"):
        from plumbing.below import formats

        return formats.source_sha256(source)
    return provenance.file_sha256(source)


def folder_in_use(out) -> bool:
    """Whether a live process holds a run folder's lock (smile.RunFolder's flock on the folder itself). A look, not
    a writer: a shared lock taken and given back at once; the kernel drops a dead process's lock."""
    try:
        fd = os.open(Path(out), os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    except BlockingIOError:
        return True
    finally:
        os.close(fd)


def atomic_write(path, write):
    """write(tmp) then rename: after a kill at any moment `path` is the old file or the new one, whole."""
    path = Path(path)
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text(path, text: str):
    atomic_write(path, lambda p: p.write_text(text))


def read_json(path):
    """The parsed file, or None if it is missing, not a regular file (never waiting on a pipe), truncated or not JSON."""
    try:
        return json.loads(smile.read_regular(path, follow=True))
    except (OSError, ValueError):
        return None


def read_demonstrations(source) -> dict:
    """smile.read_demonstrations with the labels (LABELS) that a data set has."""
    return smile.read_demonstrations(source, LABELS)


def doubtful_data(data: dict, env, source, data_env=None, allow_env_mismatch=False, strict=False) -> dict:
    """The checks beyond smile.check_demonstrations (which refuses a data set made for another task unless
    allow_env_mismatch): the labels are numbers, one per trajectory; observation rows far out of scale are a warning
    (refused with strict); actions far outside the box are a warning. Returns data with "out_of_scale" (rows,
    columns) or None."""
    env_id, n_traj = env.spec.id, len(data["traj_lengths"])
    for k in LABELS:
        if data.get(k) is not None and (np.shape(data[k]) != (n_traj,) or np.asarray(data[k]).dtype.kind not in "biuf"):
            smile.fail(f"{source}: {k} holds {np.asarray(data[k]).dtype} of shape {np.shape(data[k])}, expected one "
                       f"number per trajectory ({n_traj},)")
    warn = lambda line: print(f"warning: {line}", file=sys.stderr)  # noqa: E731  (doubtful data: the run goes on)
    outliers = out_of_scale_rows(data["observations"])
    if outliers:
        line = (f"{source}: {outliers[0]} of {len(data['observations'])} rows hold observations far out of scale in "
                f"column(s) {outliers[1]}: they set the standard deviation that standardises every row, squashing "
                f"all other rows toward 0")
        if strict:
            smile.fail(line + " (--strict)")
        warn(f"{line}; check the data (--strict refuses it)")
    low, high = env.action_space.low, env.action_space.high
    if far := float(np.mean(np.abs(data["actions"] - (high + low) / 2) > FAR_OUTSIDE * (high - low) / 2)):
        warn(f"{100 * far:.2f}% of the action entries in {source} lie more than {FAR_OUTSIDE:g}x the box's "
             f"half-width outside {env_id}'s action box: check the data's action scale")
    if data_env and data_env != env_id:
        warn(f"{source} was made for {data_env}, training on {env_id} (--allow-env-mismatch)")
    return {**data, "out_of_scale": outliers}


def out_of_scale_rows(obs: np.ndarray):
    """(rows, columns) where a few rows dominate a column's spread, else None: a column whose std is more than
    OUT_OF_SCALE times its std without its TAIL (0.1%) most extreme rows, that one not 0 (a column constant but for
    a few contacts is data). The shipped experts' data sets reach 621 (Humanoid's contact forces); a glitch of 1e6
    in 5 of 4132 rows of a unit column gives 3.5e4. The rows counted lie over 100 robust deviations out."""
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
    return int((dev[:, trips] > 100 * robust[trips]).any(axis=1).sum()), np.flatnonzero(trips).tolist()


def divergence_advice(data: dict) -> str:
    """What to try after a non-finite loss: the data when it has rows far out of scale, else the step size."""
    if data.get("out_of_scale"):
        return "the data set has observation rows far out of scale (the warning at the start): check the data"
    return "the last finite weights are kept; try a lower --lr"
