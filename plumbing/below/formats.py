"""Data sets read into the arrays of collect_demos.py's .npz, every size checked before an array is read (smile.py
imports this module when it is there). Nothing is downloaded. A problem is a ValueError with one line, which the
caller shows. Each read also gives the SHA-256 of what it read ("sha256").
    <file>.npz            collect_demos.py's format: each member's .npy header against the bytes the file stores
    minari:<dataset_id>   a Minari data set in the local store (MINARI_DATASETS_PATH, else ~/.minari/datasets)
    <file>.hdf5 / .h5     D4RL's layout: observations, actions, rewards, terminals, timeouts, one row per step;
                          a trajectory ends after each terminal or timeout (the last one at the file's end)"""

from __future__ import annotations

import hashlib
import io
import math
import os
import stat
import zipfile
from pathlib import Path

import numpy as np

MINARI = "minari:"
D4RL_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")


def read(source, keys=()) -> dict:
    """The .npz layout's arrays `keys` (those it has) from an .npz, minari:<id> (with the per-trajectory labels its
    step infos keep, as collect_demos.py --to-minari writes them) or a D4RL-layout .hdf5, and "sha256"."""
    if str(source).startswith(MINARI):
        return {**read_minari(str(source)[len(MINARI):], keys), "sha256": source_sha256(source)}
    if Path(source).suffix in (".hdf5", ".h5"):
        return read_d4rl_hdf5(Path(source))
    return read_npz(source, keys)


def read_file(path) -> bytes:
    """A regular file's bytes, never waiting on a pipe or a device."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise ValueError(f"{path} is not a regular file")
        return f.read()


def read_npz(source, keys) -> dict:
    """An .npz's members `keys`, each .npy header checked against the member's stored bytes before its array is read
    (npy_header); the hash is of the bytes read, once."""
    raw = read_file(source)
    with zipfile.ZipFile(io.BytesIO(raw)) as z:
        members = {i.filename.removesuffix(".npy"): i for i in z.infolist() if i.filename.endswith(".npy")}
        members = {k: i for k, i in members.items() if k in keys}
        headers = {k: npy_header(z, info, source) for k, info in members.items()}  # before any array is read
        rows = {k: headers[k][0][:1] for k in D4RL_KEYS if k in headers}
        if len(set(rows.values())) > 1:
            raise ValueError(f"{source}: {', '.join(f'{k} {headers[k][0]}' for k in rows)} do not have one row per step")
        data = {}
        for k, info in members.items():
            with z.open(info) as f:
                data[k] = np.lib.format.read_array(f, allow_pickle=False)
    return {**data, "sha256": hashlib.sha256(raw).hexdigest()}


def npy_header(z: zipfile.ZipFile, info: zipfile.ZipInfo, source) -> tuple:
    """(shape, dtype) of one .npz member from its .npy header, refused when it declares more bytes than the member
    holds, or holds more than its compressed bytes can (deflate expands at most 1032-fold): a small file never asks
    for more memory than its data."""
    with z.open(info) as f:
        version = np.lib.format.read_magic(f)
        if version not in ((1, 0), (2, 0)):
            raise ValueError(f"cannot read {source}: {info.filename} has .npy format {version}")
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, _, dtype = read_header(f)
    declared = math.prod(shape) * dtype.itemsize  # Python integers: no overflow
    stored = info.compress_type == zipfile.ZIP_STORED and info.file_size == info.compress_size
    deflated = info.compress_type == zipfile.ZIP_DEFLATED and info.file_size <= 1032 * info.compress_size + 1024
    if dtype.hasobject or declared > info.file_size or not (stored or deflated):
        raise ValueError(f"{source}: {info.filename} declares {shape} of {dtype} ({declared:,} bytes) in "
                         f"{info.compress_size:,} bytes of the file: not an array it holds")
    return shape, dtype


def from_episodes(episodes: list, env_id: str | None) -> dict:
    """The .npz layout from [(observations (T, obs_dim), actions (T, act_dim), rewards, terminals, timeouts)]."""
    cat = lambda i: np.concatenate([np.asarray(e[i]) for e in episodes])  # noqa: E731
    data = {k: cat(i) for i, k in enumerate(D4RL_KEYS)}
    data["traj_lengths"] = np.array([len(e[1]) for e in episodes], np.int64)
    data["traj_returns"] = np.array([float(np.sum(e[2])) for e in episodes])
    data["traj_noise"] = np.full(len(episodes), np.nan)  # no labels of expertise: SMILE needs none
    if env_id:
        data["env_id"] = np.array(str(env_id))
    return data


def open_minari(dataset_id: str):
    """minari.load_dataset from the local store, never downloading."""
    try:
        import minari
        from minari.storage.datasets_root_dir import get_dataset_path
    except ImportError:
        raise ValueError("--dataset minari:...: the minari package is missing (pip install -r requirements.txt)")
    try:
        return minari.load_dataset(dataset_id, download=False)
    except FileNotFoundError:
        raise ValueError(f"no Minari data set {dataset_id!r} in the local store {get_dataset_path()} (set "
                         f"MINARI_DATASETS_PATH to the folder that holds it; nothing is downloaded)")
    except Exception as e:  # a malformed id or a damaged store: minari's own errors vary by version
        raise ValueError(f"cannot read the Minari data set {dataset_id!r}: {type(e).__name__}: {str(e).splitlines()[0]}")


def read_minari(dataset_id: str, labels=("traj_returns", "traj_noise", "traj_checkpoint")) -> dict:
    """Observations (T+1 per episode in Minari: the last is the state after the final step) are cut to the T that
    were acted on; the labels collect_demos.py --to-minari keeps in the step infos come back."""
    ds = open_minari(dataset_id)
    if ds.observation_space.shape is None or len(ds.observation_space.shape) != 1:
        raise ValueError(f"minari:{dataset_id}: observations are {ds.observation_space}; SMILE needs flat Box observations")
    episodes, found = [], {}
    for ep in ds.iterate_episodes():
        if len(ep.actions) == 0:
            raise ValueError(f"minari:{dataset_id}: episode {ep.id} has no steps")
        episodes.append((ep.observations[:len(ep.actions)], ep.actions, ep.rewards, ep.terminations, ep.truncations))
        for key in labels:
            if isinstance(ep.infos, dict) and key in ep.infos:
                found.setdefault(key, []).append(np.asarray(ep.infos[key])[0])
    if not episodes:
        raise ValueError(f"minari:{dataset_id} holds no episode")
    data = from_episodes(episodes, ds.spec.env_spec.id if ds.spec.env_spec is not None else None)
    data.update({k: np.array(v) for k, v in found.items() if len(v) == len(episodes)})
    return data


def read_d4rl_hdf5(path: Path) -> dict:
    """An env id is read from the file's attributes 'env_id' or 'env' where it has one. The file is read once, and its
    hash is of those bytes: an array kept in another file (a link to one, HDF5 external storage, a virtual dataset)
    is refused, as the hash would not cover it."""
    try:
        import h5py
    except ImportError:
        raise ValueError(f"--dataset {path}: the h5py package is missing (pip install -r requirements.txt)")
    if not path.exists():
        raise ValueError(f"no data set at {path}")
    raw = read_file(path)
    try:
        with h5py.File(io.BytesIO(raw), "r") as f:
            if elsewhere := [k for k in D4RL_KEYS if isinstance(f.get(k, getlink=True), (h5py.ExternalLink, h5py.SoftLink))
                             or isinstance(f.get(k), h5py.Dataset) and (f[k].is_virtual or f[k].external)]:
                raise ValueError(f"{path}: {', '.join(elsewhere)} keep their data in another file or place (a link, "
                                 f"HDF5 external storage or a virtual dataset), which the data set's SHA-256 would not "
                                 f"cover: copy the arrays into the file (h5repack or h5py)")
            missing = [k for k in D4RL_KEYS if not isinstance(f.get(k), h5py.Dataset)]
            if missing:
                raise ValueError(f"{path} lacks the arrays {missing}; expected D4RL's layout {list(D4RL_KEYS)}")
            check_before_reading(path, {k: f[k] for k in D4RL_KEYS})
            arrays = {k: f[k][()] for k in D4RL_KEYS}
            env_id = next((f.attrs[a] for a in ("env_id", "env") if a in f.attrs), None)
    except OSError as e:
        raise ValueError(f"cannot read {path}: not a complete HDF5 file ({str(e).splitlines()[0]})")
    env_id = env_id.decode() if isinstance(env_id, bytes) else env_id
    N = len(arrays["actions"])
    if N == 0:
        raise ValueError(f"{path} holds no steps")
    if any(np.shape(arrays[k])[:1] != (N,) for k in D4RL_KEYS):
        raise ValueError(f"{path}: {', '.join(f'{k} {np.shape(v)}' for k, v in arrays.items())} do not have one row per step")
    ends = np.flatnonzero(arrays["terminals"].astype(bool) | arrays["timeouts"].astype(bool)) + 1
    bounds = [0, *ends[ends < N], N]
    return {**from_episodes([tuple(arrays[k][a:b] for k in D4RL_KEYS) for a, b in zip(bounds[:-1], bounds[1:])], env_id),
            "sha256": hashlib.sha256(raw).hexdigest()}


def check_before_reading(path, datasets: dict):
    """Shapes, dtypes and sizes of HDF5 datasets, from their metadata, before any is read: numbers, one row per step
    in each, observations and actions 2-D, and no more bytes than the file stores for them (gzip expands at most
    about 1032-fold): a small file that declares a huge shape is refused, never allocated."""
    rows = {k: d.shape[:1] for k, d in datasets.items()}
    if set(rows.values()) <= {(0,), ()}:
        raise ValueError(f"{path} holds no steps")
    if len(set(rows.values())) > 1 or any(len(datasets[k].shape) != 2 for k in ("observations", "actions")):
        raise ValueError(f"{path}: {', '.join(f'{k} {d.shape}' for k, d in datasets.items())} do not have one row per "
                         f"step (observations and actions 2-D)")
    for k, d in datasets.items():
        if d.dtype.kind not in "biuf":
            raise ValueError(f"{path}: {k} holds {d.dtype}, not numbers")
        if d.nbytes > 1100 * d.id.get_storage_size() + 2**20:
            raise ValueError(f"{path}: {k} declares {d.shape} of {d.dtype} ({d.nbytes:,} bytes) but the file stores "
                             f"{d.id.get_storage_size():,} bytes of it: not an array it holds")


def source_sha256(source) -> str:
    """SHA-256 of a Minari data set: every file of it in the store, names and bytes."""
    from minari.storage.datasets_root_dir import get_dataset_path

    h = hashlib.sha256()
    for f in sorted(p for p in Path(get_dataset_path(str(source)[len(MINARI):])).rglob("*") if p.is_file()):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()
