"""Demonstrations, checked at load before a run writes anything. Three sources give the same arrays:
    data/<env>/noise.npz    the collect_demos.py .npz format
    minari:<dataset_id>     a Minari data set in the local store (MINARI_DATASETS_PATH, else ~/.minari/datasets);
                            never downloaded
    <file>.hdf5             D4RL's layout: observations, actions, rewards, terminals, timeouts, one row per step,
                            trajectories split after each terminal or timeout"""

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
MINARI = "minari:"
D4RL_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")
LABELS = ("traj_noise", "traj_checkpoint", "traj_returns")  # per-trajectory labels (collect_demos.py --to-minari)


def from_episodes(episodes: list, env_id: str | None) -> dict:
    """The .npz layout from [(observations (T, obs_dim), actions (T, act_dim), rewards, terminals, timeouts)]."""
    cat = lambda i: np.concatenate([np.asarray(e[i]) for e in episodes])  # noqa: E731
    data = {k: cat(i) for i, k in enumerate(D4RL_KEYS)}
    data["traj_lengths"] = np.array([len(e[1]) for e in episodes], np.int64)
    data["traj_returns"] = np.array([float(np.sum(e[2])) for e in episodes])
    data["traj_noise"] = np.full(len(episodes), np.nan)  # no labels of expertise: SMILE needs none
    if env_id:
        data["env_id"] = np.array(env_id)
    return data


def open_minari(dataset_id: str):
    """minari.load_dataset from the local store, never downloading; a missing id or store is one line and exit 1."""
    try:
        import minari
    except ImportError:
        fail("--dataset minari:...: the minari package is missing (pip install -r requirements.txt)")
    from minari.storage.datasets_root_dir import get_dataset_path

    try:
        return minari.load_dataset(dataset_id, download=False)
    except FileNotFoundError:
        fail(f"no Minari data set {dataset_id!r} in the local store {get_dataset_path()} (set MINARI_DATASETS_PATH "
             f"to the folder that holds it; nothing is downloaded)")
    except Exception as e:  # a malformed id or a damaged store: minari's own errors vary by version
        fail(f"cannot read the Minari data set {dataset_id!r}: {type(e).__name__}: {str(e).splitlines()[0]}")


def read_minari(dataset_id: str) -> dict:
    """A Minari data set from the local store, never downloaded. Observations (T+1 per episode in Minari: the
    last is the state after the final step) are cut to the T that were acted on."""
    ds = open_minari(dataset_id)
    if ds.observation_space.shape is None or len(ds.observation_space.shape) != 1:
        fail(f"minari:{dataset_id}: observations are {ds.observation_space}; SMILE needs flat Box observations")
    episodes, labels = [], {}
    for ep in ds.iterate_episodes():
        if len(ep.actions) == 0:
            fail(f"minari:{dataset_id}: episode {ep.id} has no steps")
        episodes.append((ep.observations[:len(ep.actions)], ep.actions, ep.rewards, ep.terminations, ep.truncations))
        for key in LABELS:  # a data set written by collect_demos.py --to-minari keeps its labels in the step infos
            if isinstance(ep.infos, dict) and key in ep.infos:
                labels.setdefault(key, []).append(np.asarray(ep.infos[key])[0])
    if not episodes:
        fail(f"minari:{dataset_id} holds no episode")
    data = from_episodes(episodes, ds.spec.env_spec.id if ds.spec.env_spec is not None else None)
    data.update({k: np.array(v) for k, v in labels.items() if len(v) == len(episodes)})
    return data


def hdf5_env_id(f) -> str | None:
    """The env id an open HDF5 file records in its attributes 'env_id' or 'env', if any."""
    env_id = next((f.attrs[a] for a in ("env_id", "env") if a in f.attrs), None)
    return env_id.decode() if isinstance(env_id, bytes) else env_id


def read_d4rl_hdf5(path: Path) -> dict:
    """A D4RL-layout HDF5 file; a trajectory ends after each terminal or timeout (the last one at the file's end).
    An env id is read from the file's attributes 'env_id' or 'env' where it has one."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            missing = [k for k in D4RL_KEYS if k not in f]
            if missing:
                fail(f"{path} lacks {missing}; expected D4RL's layout {list(D4RL_KEYS)}")
            arrays = {k: f[k][()] for k in D4RL_KEYS}
            env_id = hdf5_env_id(f)
    except OSError as e:
        fail(f"cannot read {path}: not a complete HDF5 file ({str(e).splitlines()[0]})")
    N = len(arrays["actions"])
    if N == 0:
        fail(f"{path} holds no steps")
    if any(np.shape(arrays[k])[:1] != (N,) for k in D4RL_KEYS):
        fail(f"{path}: {', '.join(f'{k} {np.shape(v)}' for k, v in arrays.items())} do not have one row per step")
    ends = np.flatnonzero(arrays["terminals"].astype(bool) | arrays["timeouts"].astype(bool)) + 1
    bounds = [0, *ends[ends < N], N]
    episodes = [tuple(arrays[k][a:b] for k in D4RL_KEYS) for a, b in zip(bounds[:-1], bounds[1:])]
    return from_episodes(episodes, env_id)


def read_npz(path: Path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as e:
        fail(f"cannot read {path}: not a complete .npz data set ({type(e).__name__}: {str(e).splitlines()[0]})")


def read_demonstrations(source) -> dict | None:
    """The arrays of a data set in the .npz layout, from an .npz, a minari:<id> or a D4RL .hdf5 (None: no such file)."""
    if str(source).startswith(MINARI):
        return read_minari(str(source)[len(MINARI):])
    path = Path(source)
    if not path.exists():
        return None
    return read_d4rl_hdf5(path) if path.suffix in (".hdf5", ".h5") else read_npz(path)


def env_of(source) -> str | None:
    """The env id a data set records (an .npz's env_id, a Minari data set's env spec, an HDF5 file's attribute),
    read without loading its steps."""
    if str(source).startswith(MINARI):
        spec = open_minari(str(source)[len(MINARI):]).spec.env_spec
        return spec.id if spec is not None else None
    path = Path(source)
    try:
        if path.suffix in (".hdf5", ".h5"):
            import h5py

            with h5py.File(path, "r") as f:
                return hdf5_env_id(f)
        with np.load(path, allow_pickle=False) as f:  # an .npz loads one array at a time
            return str(f["env_id"]) if "env_id" in f.files else None
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error):
        read_demonstrations(source)  # a damaged file: reading it says what is wrong, in one line (exit 1)
        raise


def source_sha256(source) -> str:
    """SHA-256 of a data set's bytes: the file, or for minari:<id> every file of the data set in the store."""
    if not str(source).startswith(MINARI):
        return file_sha256(source)
    from minari.storage.datasets_root_dir import get_dataset_path

    h = hashlib.sha256()
    for f in sorted(p for p in Path(get_dataset_path(str(source)[len(MINARI):])).rglob("*") if p.is_file()):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()
FAR_OUTSIDE = 5.0  # warn when an action lies more than 5 half-widths of the box from its centre


def load_dataset(path, env, extra=(), allow_env_mismatch: bool = False, strict: bool = False) -> dict:
    """Read (an .npz, minari:<id> or a D4RL .hdf5) and check a data set against env's spaces; floats become float32.
    `extra` names per-trajectory keys a caller needs (the baselines), None where absent.
    Every problem is one line and exit 1, before the run writes anything."""
    env_id = env.spec.id
    data = read_demonstrations(path)
    path = path if str(path).startswith(MINARI) else Path(path)
    if data is None:
        fail(f"no data set at {path}. Make one with:\n    python collect_demos.py --env {env_id}   (or pass --dataset PATH)")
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
