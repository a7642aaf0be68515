"""A run's folder: provenance (config.json, summary.json), atomic files, refusal to overwrite, resume,
signals, and `launch`, the frame of one run of a CLI."""

from __future__ import annotations

import csv
import errno
import fcntl
import hashlib
import io
import json
import math
import os
import signal
import subprocess
import sys
import time
from contextlib import closing, contextmanager
from dataclasses import asdict
from pathlib import Path

import numpy as np

from plumbing import ROOT
from plumbing.demos import load_dataset, source_sha256
from plumbing.evaluation import make_env
from plumbing.flags import fail, seed_everything


def progress_row(iteration, samples, returns, n_traj, n_trans, d_loss, p_loss, wall_s) -> list:
    """One row of progress.csv (columns PROGRESS)."""
    return [iteration, samples, f"{returns.mean():.2f}", f"{returns.std():.2f}", n_traj, n_trans, f"{d_loss:.5f}",
            f"{p_loss:.5f}", f"{wall_s:.1f}"]


def recorded_argv(argv) -> list:
    """A command line as runs record it: absolute paths made repo-relative, and a module of a package (sys.argv[0]
    of `python -m baselines` is baselines/__main__.py) as the -m command that runs it."""
    argv = list(argv)
    if argv and argv[0].endswith(".py"):
        script = Path(repo_path(argv[0]))
        if not script.is_absolute() and len(script.parts) > 1:
            argv = ["-m", ".".join(script.with_suffix("").parts).removesuffix(".__main__"), *argv[1:]]
    return [repo_path(a) if os.path.isabs(a) else a for a in argv]


def repo_path(path) -> str:
    """A path as it is recorded: relative to the repository where it lies inside it, also when it lies there behind
    a link (data/ linked to another disk) or is reached through one."""
    for p in (Path(os.path.abspath(path)), Path(path).resolve()):
        try:
            return str(p.relative_to(ROOT))
        except ValueError:
            pass
    return str(path)


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, timeout=5)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return out.stdout.strip() + ("-dirty" if dirty else "") if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def strict_json(obj) -> str:
    """JSON with null for NaN/inf (json.dumps would write the invalid token NaN)."""
    def clean(x):
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x
    return json.dumps(clean(obj), indent=1, allow_nan=False) + "\n"


def csv_text(header, rows) -> str:
    buf = io.StringIO(newline="")
    writer = csv.writer(buf)
    writer.writerow(header)
    writer.writerows(rows)
    return buf.getvalue()


def read_json(path):
    """The parsed file, or None if it is missing, truncated or not JSON."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


TMP_PREFIX = ".tmp-"
PROGRESS = ["iteration", "samples", "return_mean", "return_std", "n_trajectories", "n_transitions",
            "denoiser_loss", "policy_loss", "wall_s"]  # one row per evaluation, every method
FILTER_LOG = ["iteration", "traj_index", "predicted_t", "kept", "applied"]  # one row per trajectory per filter pass


def atomic_write(path: Path, write):
    """write(tmp) then rename: after a kill at any moment `path` is the old file or the new one, whole.
    The temporary name carries the writer's PID; it is removed if writing fails, and one left by SIGKILL
    is removed by the next RunFolder on the folder once its process is gone."""
    path = Path(path)
    tmp = path.with_name(f"{TMP_PREFIX}{os.getpid()}-{path.name}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text(path, text: str):
    atomic_write(path, lambda p: p.write_text(text))


CHECKSUMS = "checksums.json"  # SHA-256 of model.pt and state.pt, the current and the previous one


def matches_checksum(path) -> bool:
    """Whether a run file's bytes match a SHA-256 recorded for it in its folder's checksums.json (no record, as in
    runs made before checksums were kept: True)."""
    path = Path(path)
    recorded = (read_json(path.parent / CHECKSUMS) or {}).get(path.name)
    return not recorded or hashlib.sha256(path.read_bytes()).hexdigest() in recorded


LOCK = ".lock"  # in every run folder: the advisory lock of its one writer, and that writer's PID
IN_USE = "is in use by process"  # the refusal's words, which the launcher looks for in the output of a CLI it ran


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # alive, another user's
    return True


def lock_holder(out) -> int | None:
    """The PID of the live process that holds `out`'s lock, or None. The kernel drops the lock of a process that
    dies, however it dies, so there is no stale lock to clean up."""
    try:
        fd = os.open(Path(out) / LOCK, os.O_RDONLY)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    except BlockingIOError:
        text = os.pread(fd, 32, 0).decode(errors="replace").strip()
        return int(text) if text.isdigit() else -1  # -1: locked, PID not written yet
    finally:
        os.close(fd)


def take_lock(out) -> int:
    """One writer per run folder: an exclusive flock on out/.lock, held until release_lock or the process's end
    (a file descriptor). A second process gets exit 2 with the live PID. Retried for half a second, so that
    another process's look at the lock (lock_holder) is not mistaken for a writer."""
    try:
        fd = os.open(Path(out) / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
        fail(f"cannot use --out {repo_path(out)}: {e.strerror or e}", 2)
    for _ in range(10):
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            time.sleep(0.05)
    else:
        text = os.pread(fd, 32, 0).decode(errors="replace").strip()
        os.close(fd)
        fail(f"{repo_path(out)} {IN_USE} {text or '(starting)'}: another run writes there; wait for it to end, "
             f"or choose another --out", 2)
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


def release_lock(fd: int | None):
    if fd is not None:
        os.close(fd)  # closing the descriptor drops the flock


def remove_stale_temporaries(out: Path):
    """Temporary files of processes that are gone (SIGKILL mid-write); a live writer's are left alone."""
    for tmp in out.glob(f"{TMP_PREFIX}*"):
        pid = tmp.name[len(TMP_PREFIX):].split("-", 1)[0]
        if not (pid.isdigit() and pid_alive(int(pid))):
            tmp.unlink(missing_ok=True)


class RunFolder:
    """One run's folder, with one writer: the process that opens it holds its lock (`take_lock`) until `close`.
    A finished run (or one that stopped for good) is never overwritten without --force, nor is an unfinished
    run of another configuration; an unfinished run of the same configuration with a saved training state is
    resumed."""

    FILES = ("config.json", "progress.csv", "filter.csv", "summary.json", "eval.npz", "model.pt", "state.pt",
             "model.zip", "vecnormalize.pkl", CHECKSUMS)
    IGNORED = {"out", "device", "threads", "force", "allow_env_mismatch", "strict", "tensorboard"}  # keys that do
    # not change what a run computes

    def __init__(self, out, config: dict, force: bool = False, tensorboard: str | None = None):
        self.out = Path(out)
        self.resume, self.board = False, None
        try:
            self.out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            fail(f"cannot use --out {repo_path(self.out)}: {e.strerror or e}", 2)
        self.lock = take_lock(self.out)  # before anything is read or written
        try:
            self.open(config, force)
            if tensorboard:
                self.board = TensorBoard(tensorboard, resume=self.resume)
        except BaseException:
            self.close()
            raise

    def open(self, config: dict, force: bool):
        remove_stale_temporaries(self.out)
        old_summary, old_config = read_json(self.out / "summary.json"), read_json(self.out / "config.json")
        exists = any((self.out / f).exists() for f in self.FILES)
        if exists and force:
            for f in self.FILES:
                (self.out / f).unlink(missing_ok=True)
        elif exists:
            status = (old_summary or {}).get("status")
            if status is not None and status != "interrupted":
                fail(f"{self.out} holds a run that ended with status {status!r}; pass --force to overwrite it "
                     f"or choose another --out", 2)
            diff = self.differences(old_config, config)
            if diff:
                fail(f"{self.out} holds an unfinished run of another configuration (differs in: {', '.join(diff)}); "
                     f"pass --force to start it over or choose another --out", 2)
            self.resume = (self.out / "state.pt").exists()
        if not self.resume:
            write_text(self.out / "config.json", strict_json(config))

    def close(self):
        """Give up the folder's lock: another process may write there now."""
        if self.board is not None:
            self.board.close()
        release_lock(self.lock)
        self.lock = None

    @classmethod
    def differences(cls, old, new) -> list:
        if old is None:
            return ["config.json (missing or unreadable)"]
        # the data set is the same when its SHA-256 is: the path it was spelled with (../d.npz) does not count
        keys = (set(old) | set(new)) - cls.IGNORED - {"argv", "git_commit", "device_used", "versions", "dataset"}
        return sorted(k for k in keys if json.dumps(old.get(k)) != json.dumps(new.get(k)))

    def save_torch(self, name, obj):
        """torch.save, atomically, once the bytes' SHA-256 is in checksums.json. The record keeps the previous
        hash too, so a kill between the two writes leaves a file that still matches its record."""
        import torch

        buf = io.BytesIO()
        torch.save(obj, buf)
        data = buf.getvalue()
        sums = read_json(self.out / CHECKSUMS) or {}
        sums[name] = [hashlib.sha256(data).hexdigest(), *sums.get(name, [])[:1]]
        write_text(self.out / CHECKSUMS, strict_json(sums))
        atomic_write(self.out / name, lambda p: p.write_bytes(data))

    def load_state(self):
        """The saved training state, or None (with a warning: the run starts over) when state.pt is unreadable or
        does not match its recorded SHA-256 (damaged bytes)."""
        import torch

        path = self.out / "state.pt"
        try:
            if not matches_checksum(path):
                print(f"warning: {path} does not match its SHA-256 in {CHECKSUMS} (damaged); starting over", file=sys.stderr)
                return None
            return torch.load(path, map_location="cpu", weights_only=False)
        except Exception as e:  # noqa: BLE001 - any unreadable state: start over
            print(f"warning: {path} is unreadable ({type(e).__name__}); starting over", file=sys.stderr)
            return None

    def save(self, progress, returns: dict, model=None, state=None, filter_log=None, key="iterations"):
        """One evaluation's files, each whole: progress.csv, filter.csv, eval.npz (returns: {key: episode
        returns}), model.pt (the weights to use) and, last, state.pt (what a resume needs). A full disk is one
        line and exit 1: the files of the previous save stay whole, so the rerun resumes from there."""
        try:
            self.write_all(progress, returns, model, state, filter_log, key)
            if self.board is not None:
                self.board.write(progress)
        except OSError as e:
            if e.errno != errno.ENOSPC:
                raise
            fail(f"disk full while saving in {repo_path(self.out)}; the last save is whole: free space and rerun the "
                 f"same command to resume", 1)

    def write_all(self, progress, returns, model, state, filter_log, key):
        self.write_csv("progress.csv", PROGRESS, progress)
        if filter_log is not None:
            self.write_csv("filter.csv", FILTER_LOG, filter_log)
        keys = sorted(returns)
        self.write_npz("eval.npz", **{key: np.array(keys, dtype=np.int64), "returns": np.stack([returns[k] for k in keys])})
        if model is not None:
            self.save_torch("model.pt", model)
        if state is not None:
            self.save_torch("state.pt", state)

    def write_csv(self, name, header, rows):
        write_text(self.out / name, csv_text(header, rows))

    def write_npz(self, name, **arrays):
        atomic_write(self.out / name, lambda p: np.savez(p, **arrays))  # p ends in .npz: kept as is

    def write_json(self, name, obj):
        write_text(self.out / name, strict_json(obj))


class TensorBoard:
    """--tensorboard DIR: progress.csv's scalars as TensorBoard events (torch.utils.tensorboard), one point per
    evaluation, the step being the samples used; a NaN (no loss yet) is left out. A resumed run writes only the
    rows after the last step already in DIR: a kill between the two writes loses no point and repeats none."""

    TAGS = {"return_mean": "return/mean", "return_std": "return/std", "n_trajectories": "data/trajectories",
            "n_transitions": "data/transitions", "denoiser_loss": "loss/denoiser", "policy_loss": "loss/policy"}

    def __init__(self, logdir, resume: bool = False):
        try:
            from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            fail("--tensorboard needs the tensorboard package (pip install -r requirements.txt)")
        self.last_step = -1
        for f in sorted(Path(logdir).glob("events.out.tfevents.*")) if resume else []:
            events = EventAccumulator(str(f))
            events.Reload()
            if "return/mean" in events.Tags()["scalars"]:
                self.last_step = max([self.last_step] + [e.step for e in events.Scalars("return/mean")])
        self.writer = SummaryWriter(str(logdir))

    def write(self, rows):
        for row in rows:
            r = dict(zip(PROGRESS, row))
            if int(r["samples"]) <= self.last_step:
                continue
            for column, tag in self.TAGS.items():
                if np.isfinite(float(r[column])):
                    self.writer.add_scalar(tag, float(r[column]), int(r["samples"]))
            self.last_step = int(r["samples"])
        self.writer.flush()

    def close(self):
        self.writer.close()


def run_config(args, variant: str, device, **extra) -> dict:
    """config.json: every argument (paths repo-relative), the data set's hash, argv, commit, versions."""
    import gymnasium
    import stable_baselines3
    import torch

    return {**asdict(args), "dataset": repo_path(args.dataset), "out": repo_path(args.out),
            "dataset_sha256": source_sha256(args.dataset), "variant": variant,
            "argv": recorded_argv(sys.argv), "git_commit": git_commit(),
            "device_used": str(device), "versions": {"torch": torch.__version__, "gymnasium": gymnasium.__version__,
                                                     "stable_baselines3": stable_baselines3.__version__}, **extra}


def summary(args, variant: str, status: str, evals: dict, iteration: int, samples: int, wall_s: float, train_s: float,
            **extra) -> dict:
    """summary.json's numbers (null where there is none yet); evals: {iteration: episode returns}."""
    its = sorted(evals)
    means = [float(evals[i].mean()) for i in its]
    best = int(np.argmax(means)) if its else None
    return {"status": status, "variant": variant, "env": args.env, "seed": args.seed,
            "final_return_mean": means[-1] if its else None, "final_return_std": float(evals[its[-1]].std()) if its else None,
            "best_return_mean": means[best] if its else None, "best_iteration": its[best] if its else None,
            "iterations": iteration, "samples": samples, "wall_s": wall_s,
            "train_iterations_per_s": iteration / train_s if train_s > 0 else None, **extra}


def closing_line(summary: dict, n_traj: int, expert_return: float | None, out) -> str:
    """The line a run ends with: how it ended, final and best return, the expert's return and the normalised
    score ((final - random) / (expert - random), random: results/random_returns.json), what is left of D, where."""
    if summary.get("final_return_mean") is None:
        return f"{summary['status']} before the first evaluation; wrote {repo_path(out)}"
    final, best = summary["final_return_mean"], summary["best_return_mean"]
    random = (read_json(ROOT / "results" / "random_returns.json") or {}).get(summary["env"], {}).get("mean")
    line = (f"{summary['status']} at iteration {summary['iterations']} ({summary['samples']:.2e} samples): final return "
            f"{final:.1f} +- {summary['final_return_std']:.1f}, best {best:.1f} (iteration {summary['best_iteration']})")
    if expert_return is not None:
        line += f"; expert {expert_return:.1f}"
        if random is not None and expert_return != random:
            line += f", normalised {(final - random) / (expert_return - random):.3f}"
    left = summary.get("n_trajectories_final")
    return line + (f"; {left} of {n_traj} trajectories left" if left is not None else "") + f"; wrote {repo_path(out)}"


def launch(args, variant: str, run, summarize) -> dict:
    """The frame of one run: threads, seeds, device, env and data (checked before anything is written),
    the run folder, signals and summary.json. run(args, folder, signals, env, data, device) trains and
    returns (status, saved state); summarize(saved or None, status) gives the summary. Exit 130/143 on
    SIGINT/SIGTERM (the summary then tells the last save), 1 on divergence."""
    import torch

    torch.set_num_threads(args.threads)
    seed_everything(args.seed)
    device = torch.device(("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device)
    env = make_env(args.env)
    data = load_dataset(args.dataset, env, allow_env_mismatch=args.allow_env_mismatch, strict=args.strict)
    config = run_config(args, variant, device)
    with StopSignals() as signals:
        with signals.held():
            folder = RunFolder(args.out, config, args.force, getattr(args, "tensorboard", None))
        with closing(folder):  # its lock is given up when the run ends, however it ends
            try:
                status, saved = run(args, folder, signals, env, data, device)
                code = 1 if status == "diverged" else 0
            except Interrupted as stop:
                status, code = "interrupted", stop.exit_code
                saved = folder.load_state() if (folder.out / "state.pt").exists() else None  # what is on disk
                print(f"\ninterrupted ({stop}) at iteration {saved['iteration'] if saved else 0} (the last save): "
                      f"rerun the same command to resume; progress so far is in {folder.out}", file=sys.stderr)
            with signals.held():
                summary = {**summarize(saved, status), "git_commit": config["git_commit"]}
                folder.write_json("summary.json", summary)
    if status != "interrupted":
        print(closing_line(summary, len(data["traj_lengths"]), data["expert_return"], folder.out))
    if code:
        raise SystemExit(code)
    return summary


# ---------------------------------------------------------------------------------------------
# Signals: SIGINT and SIGTERM stop a run cleanly (exit 130 / 143), never in the middle of a save
# ---------------------------------------------------------------------------------------------
class Interrupted(BaseException):
    """Raised in the main thread by SIGINT or SIGTERM (a BaseException, like KeyboardInterrupt, so that
    no library's `except Exception` swallows it)."""

    def __init__(self, signum):
        super().__init__(signal.Signals(signum).name)
        self.signum, self.exit_code = signum, 128 + signum


class StopSignals:
    def __init__(self):
        self.pending, self.depth, self.old, self.stopping = None, 0, {}, False

    def _handler(self, signum, frame):
        if self.stopping:
            return  # a second signal while the first one's stop is under way (Ctrl-C twice, two SIGTERMs)
        if self.depth:
            self.pending = signum  # raised when the save in progress is complete
        else:
            self.stopping = True
            raise Interrupted(signum)

    def __enter__(self):
        for s in (signal.SIGINT, signal.SIGTERM):
            self.old[s] = signal.signal(s, self._handler)
        return self

    def __exit__(self, *exc):
        for s, h in self.old.items():
            signal.signal(s, h)

    @contextmanager
    def held(self):
        """No Interrupted inside this block; a signal that arrives is raised at its end."""
        self.depth += 1
        try:
            yield
        finally:
            self.depth -= 1
            if not self.depth and self.pending is not None and not self.stopping:
                signum, self.pending, self.stopping = self.pending, None, True
                raise Interrupted(signum)
