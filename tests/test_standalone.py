"""smile.py is a leaf: copied alone into an empty folder beside an .npz, and run with `python -I` (so that no module of
the repository can be imported), it trains, resumes exactly after SIGKILL, refuses a second writer and bad input with
one line, and says which repository file a flag's extra needs. The project's import graph has no cycle."""

import ast
import shutil
import signal
import subprocess
import sys

import pytest

from conftest import RESUMABLE, ROOT, TINY, files_of, n_rows, outcome, wait_for

STDLIB_OR_CORE = set(sys.stdlib_module_names) | {"numpy", "torch", "gymnasium", "tqdm", "mujoco", "__future__"}


@pytest.fixture
def alone(tmp_path, tiny_dataset):
    folder = tmp_path / "alone"
    folder.mkdir()
    shutil.copy(ROOT / "smile.py", folder / "smile.py")
    shutil.copy(tiny_dataset, folder / "d.npz")
    return folder


def smile_alone(folder, *argv, wait=True):
    cmd = [sys.executable, "-I", "smile.py", "--dataset", "d.npz", *argv]
    if wait:
        return subprocess.run(cmd, cwd=folder, capture_output=True, text=True, timeout=300)
    return subprocess.Popen(cmd, cwd=folder, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_smile_py_alone_runs_resumes_and_refuses(alone):
    res = smile_alone(alone, "--out", "full", *RESUMABLE)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "finished at iteration 600" in res.stdout and (alone / "full" / "model.pt").exists()
    proc = smile_alone(alone, "--out", "killed", *RESUMABLE, wait=False)  # SIGKILL mid-run, then the same command
    try:
        wait_for(lambda: n_rows(alone / "killed") >= 4 or proc.poll() is not None)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert n_rows(alone / "killed") < 13, "the run ended before it was killed: no resume was tested"
    res = smile_alone(alone, "--out", "killed", *RESUMABLE)
    assert res.returncode == 0 and "resuming killed from iteration" in res.stderr, res.stderr[-2000:]
    assert outcome(alone / "killed") == outcome(alone / "full")  # progress.csv, filter.csv and summary: the same
    writer = smile_alone(alone, "--out", "busy", *RESUMABLE, "--iterations", "1000000", wait=False)  # a second writer on a live folder
    try:
        wait_for(lambda: (alone / "busy" / "config.json").exists())
        res = smile_alone(alone, "--out", "busy", *RESUMABLE, "--iterations", "1000000")
        assert res.returncode == 2 and "busy is in use by another run" in res.stderr
    finally:
        writer.kill()
        writer.wait()
    res = smile_alone(alone, "--out", "full", *RESUMABLE)  # a finished run is not overwritten
    assert res.returncode == 2 and "pass --force" in res.stderr


@pytest.mark.parametrize("argv, code, message", [
    (["--lr", "fast"], 2, "invalid float value"),
    (["--seed", str(2**32)], 2, "--seed must be in [0, 2^32)"),
    (["--env", "Hopper-v4"], 1, "was made for HalfCheetah-v4, not Hopper-v4"),
    (["--dataset", "minari:mujoco/hopper/expert-v0"], 2, "need plumbing/below/formats.py of the repository"),
    (["--dataset", "d.hdf5"], 2, "need plumbing/below/formats.py of the repository"),
    (["--tensorboard", "tb"], 2, "--tensorboard needs plumbing/below/tensorboard.py of the repository"),
])
def test_smile_py_alone_bad_input_and_extras_are_one_line(alone, argv, code, message):
    res = smile_alone(alone, "--out", "o", *argv, *TINY)
    assert res.returncode == code and message in res.stderr, res.stderr
    assert "Traceback" not in res.stderr and len([line for line in res.stderr.splitlines() if "error:" in line]) == 1
    assert not (alone / "o" / "progress.csv").exists()


def test_smile_py_alone_without_a_data_set_names_what_it_needs(alone):
    res = subprocess.run([sys.executable, "-I", "smile.py", "--env", "Hopper-v4"], cwd=alone, capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 1 and res.stderr.strip().splitlines()[-1] == (
        "error: no data set at data/Hopper-v4/noise.npz: make one with python collect_demos.py --env Hopper-v4, or "
        "pass --dataset PATH")
    res = subprocess.run([sys.executable, "-I", "smile.py"], cwd=alone, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "pass --dataset D.npz" in res.stderr and "Traceback" not in res.stderr


def test_smile_py_alone_refuses_another_tasks_data_and_values_of_no_plausible_scale(alone, tiny_dataset):
    """A data set recorded for another task (with the same spaces) is refused unless --allow-env-mismatch; another
    version of the same task is not another task; 5 rows at 1e30 are refused by name; each a line, nothing written."""
    import numpy as np

    d = dict(np.load(tiny_dataset))
    np.savez(alone / "walker.npz", **{**d, "env_id": np.array("Walker2d-v4")})  # 17 / 6 dimensions, as HalfCheetah
    np.savez(alone / "v5.npz", **{**d, "env_id": np.array("HalfCheetah-v5")})
    far = d["observations"].copy()
    far[[3, 9, 20, 41, 77]] = 1e30
    np.savez(alone / "far.npz", **{**d, "observations": far})
    for argv, code, message in [(["--dataset", "walker.npz", "--env", "HalfCheetah-v4"], 1, "was made for Walker2d-v4, not HalfCheetah-v4"),
                                (["--dataset", "far.npz"], 1, "5 rows hold observations beyond +-1e+06")]:
        res = subprocess.run([sys.executable, "-I", "smile.py", *argv, "--out", "o", *TINY], cwd=alone, capture_output=True,
                             text=True, timeout=300)
        assert res.returncode == code and message in res.stderr and "Traceback" not in res.stderr, res.stderr
        assert not (alone / "o").exists()
    for argv in (["--dataset", "walker.npz", "--env", "HalfCheetah-v4", "--allow-env-mismatch"],
                 ["--dataset", "v5.npz", "--env", "HalfCheetah-v4"]):
        res = subprocess.run([sys.executable, "-I", "smile.py", *argv, "--out", "ok", "--force", *TINY], cwd=alone,
                             capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stderr[-1500:]


def test_the_default_data_set_is_made_first_where_collect_demos_py_is_beside(alone, tiny_dataset):
    """`python smile.py --env ENV` with no data/ENV/noise.npz: beside collect_demos.py it runs it first (a process of
    its own, one line says so), then trains on what it made; alone it names the command (the test above)."""
    (alone / "collect_demos.py").write_text(  # a stand-in that writes the tiny data set where it is asked to
        "import shutil, sys\nout = sys.argv[sys.argv.index('--out') + 1]\nimport os\n"
        f"os.makedirs(os.path.dirname(out), exist_ok=True)\nshutil.copy({str(tiny_dataset)!r}, out)\n")
    res = subprocess.run([sys.executable, "-I", "smile.py", "--env", "HalfCheetah-v4", "--out", "o", *TINY], cwd=alone,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-1500:]
    assert "no data set at data/HalfCheetah-v4/noise.npz: making it with python collect_demos.py" in res.stderr
    assert (alone / "data" / "HalfCheetah-v4" / "noise.npz").exists() and (alone / "o" / "summary.json").exists()


def project_imports() -> dict:
    """{module: project modules it imports anywhere, function-local imports included}."""
    files = [p for p in ROOT.rglob("*.py") if ".git" not in p.parts]
    name = lambda p: ".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")  # noqa: E731
    modules = {name(p): p for p in files}
    graph = {}
    for mod, path in modules.items():
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            targets = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
                if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 else [])
            deps |= {t for t in targets if t in modules and t != mod}
        graph[mod] = deps
    return graph


def test_smile_py_imports_only_the_standard_library_and_its_four_packages_at_the_top():
    tree = ast.parse((ROOT / "smile.py").read_text())
    top = {a.name.split(".")[0] for n in tree.body if isinstance(n, ast.Import) for a in n.names}
    top |= {n.module.split(".")[0] for n in tree.body if isinstance(n, ast.ImportFrom)}
    assert top <= STDLIB_OR_CORE, top - STDLIB_OR_CORE
    assert project_imports()["smile"] <= {"plumbing.below", "plumbing.below.formats", "plumbing.below.provenance",
                                         "plumbing.below.tensorboard"}  # where they are there
    below = [m for m in project_imports() if m.startswith("plumbing.below")]
    assert below and not any(project_imports()[m] for m in below)  # below smile.py: they import nothing of the project


def test_the_import_graph_has_no_cycle():
    graph, done, path = project_imports(), set(), []

    def visit(mod):
        if mod in path:
            raise AssertionError(f"import cycle: {' -> '.join(path[path.index(mod):] + [mod])}")
        if mod in done:
            return
        path.append(mod)
        for dep in sorted(graph[mod]):
            visit(dep)
        path.pop()
        done.add(mod)

    for mod in sorted(graph):
        visit(mod)
    assert "plumbing.below.formats" in graph and "smile" in graph["collect_demos"]  # the graph is the project's


def test_smile_py_alone_keeps_its_guarantees_after_signals_damage_links_a_full_disk_and_a_closed_stdout(alone):
    """Copied alone under `python -I`: SIGTERM, then SIGINT, mid-run and the same command after each give the numbers
    of an uninterrupted run; a state.pt that is a pickle of code runs nothing and one with a flipped byte is named,
    and the run starts over; a temporary planted as a link to a file outside --out leaves that file as it was; a
    file-size limit (a full disk) at a resume is one line, exit 1, and leaves the last state.pt as it was; a closed
    stdout (`| head`) leaves the run going to its summary."""
    import io
    import os
    import resource

    import torch

    def stop_mid_run(out, signum):
        before = n_rows(alone / out)  # a resume renders these again first: wait for two evaluations of its own
        proc = smile_alone(alone, "--out", out, *RESUMABLE, wait=False)
        try:
            wait_for(lambda: n_rows(alone / out) >= max(3, before + 2) or proc.poll() is not None)
            proc.send_signal(signum)
            assert proc.wait(timeout=60) == 128 + signum
        finally:
            proc.kill()
        assert n_rows(alone / out) < 13, "the run ended before its signal: no resume was tested"

    assert smile_alone(alone, "--out", "full", *RESUMABLE).returncode == 0
    for signum in (signal.SIGTERM, signal.SIGINT):
        stop_mid_run("stopped", signum)
    state = (alone / "stopped" / "state.pt").read_bytes()
    limited = subprocess.run([sys.executable, "-I", "smile.py", "--dataset", "d.npz", "--out", "stopped", *RESUMABLE],
                             cwd=alone, capture_output=True, text=True, timeout=300,
                             preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096)))
    assert limited.returncode == 1 and "File too large" in limited.stderr and "Traceback" not in limited.stderr
    assert (alone / "stopped" / "state.pt").read_bytes() == state  # the last save stands
    res = smile_alone(alone, "--out", "stopped", *RESUMABLE)
    assert res.returncode == 0 and "resuming stopped from iteration" in res.stderr, res.stderr[-1500:]
    assert files_of(alone / "stopped") == files_of(alone / "full")  # file by file

    class Code:
        def __reduce__(self):
            return os.system, (f"touch {alone / 'ran'}",)

    outside = alone / "outside.txt"
    outside.write_text("not the run's")
    for name, message in [("code", "does not load as weights"), ("flipped", "state.pt is ")]:
        stop_mid_run(name, signal.SIGTERM)
        raw = bytearray((alone / name / "state.pt").read_bytes())
        raw[len(raw) // 2] ^= 1  # inside the weights' records
        torch.save({"x": Code()}, planted := io.BytesIO())
        (alone / name / "state.pt").write_bytes(planted.getvalue() if name == "code" else bytes(raw))
        (alone / name / ".tmp-state.pt").symlink_to(outside)
        res = smile_alone(alone, "--out", name, *RESUMABLE)
        assert res.returncode == 0 and f"; starting {name} over" in res.stderr and message in res.stderr, res.stderr[-1500:]
        assert outside.read_text() == "not the run's" and outcome(alone / name) == outcome(alone / "full")
    assert not (alone / "ran").exists()  # the pickle's code never ran

    proc = smile_alone(alone, "--out", "closed", *RESUMABLE, wait=False)
    proc.stdout.readline()
    proc.stdout.close()
    assert proc.wait(timeout=300) == 0 and "Traceback" not in proc.stderr.read()
    assert outcome(alone / "closed") == outcome(alone / "full")
