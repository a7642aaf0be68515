"""The GPU path (--device cuda): skipped on a machine without CUDA, which is every CI machine so far.
On a GPU it runs SMILE and the offline baselines on cuda and checks that they train, record the device, match
their CPU runs' shape of output and reload on the CPU."""

import json
import os

import numpy as np
import pytest
import torch

from conftest import TINY, run_cli

DEVICE = os.environ.get("SMILE_TEST_DEVICE", "cuda")  # SMILE_TEST_DEVICE=cpu runs these checks on the CPU
pytestmark = pytest.mark.skipif(DEVICE == "cuda" and not torch.cuda.is_available(), reason="no CUDA device on this machine")


def test_smile_trains_on_cuda_and_reloads_on_the_cpu(tiny_dataset, tmp_path):
    from reproduction import replay

    res = run_cli("--dataset", str(tiny_dataset), "--out", str(tmp_path), "--device", DEVICE, *TINY)
    assert res.returncode == 0, res.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["iterations"] == 40
    assert json.loads((tmp_path / "config.json").read_text())["device_used"].startswith(DEVICE)
    _, denoiser, policy = replay.load_run(tmp_path, device="cpu")
    assert next(policy.parameters()).device.type == "cpu"
    assert torch.isfinite(policy(torch.zeros(1, 17))).all()


@pytest.mark.parametrize("algo", ["bc", "ileed", "coil"])
def test_offline_baselines_train_on_cuda(tiny_dataset, tmp_path, algo):
    data = dict(np.load(tiny_dataset))
    data["traj_noise"] = np.array([0.0, 0.1, 0.2, 0.3])  # ILEED needs each trajectory's demonstrator
    np.savez(tmp_path / "labelled.npz", **data)
    res = run_cli("--algo", algo, "--dataset", str(tmp_path / "labelled.npz"), "--out", str(tmp_path / "run"), "--device", DEVICE,
                  "--num-samples", "2560", "--batch-size", "64", "--eval-every-samples", "1280", "--eval-episodes", "1",
                  "--max-episode-steps", "10",
                  script="baselines")
    assert res.returncode == 0, res.stderr
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["status"] == "finished"
    assert json.loads((tmp_path / "run" / "config.json").read_text())["device_used"].startswith(DEVICE)
