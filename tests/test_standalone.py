"""smile.py is a leaf: copied alone into an empty folder beside an .npz, and run with `python -I` (so that no module of
the repository can be imported), it trains, resumes exactly after SIGKILL, refuses a second writer and bad input with
one line, and says which repository file a flag's extra needs. The project's import graph has no cycle."""

import ast
import shutil
import signal
import subprocess
import sys

import pytest

from conftest import RESUMABLE, ROOT, TINY, n_rows, outcome, wait_for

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
